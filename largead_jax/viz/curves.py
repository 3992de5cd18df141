"""Line plots (matplotlib, drawn off-screen): the training curves of a run and the ablation's
weight sweep."""
from __future__ import annotations

from pathlib import Path


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path, dpi) -> Path:
    plt = _pyplot()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def loss_curves(records: list[dict], path, title: str = "pretraining") -> Path:
    """Every loss term (the `loss*` keys of metrics.jsonl records) against the step; the total
    on its own axis above the terms; below them, when recorded, each term's backbone gradient
    norm (`grad_norm/<term>`) beside the total's (before clipping)."""
    plt = _pyplot()
    if not records:
        raise ValueError("no metric records to plot")
    steps = [r["step"] for r in records]
    terms = sorted({k for r in records for k in r if k.startswith("loss_")})
    norms = sorted({k for r in records for k in r if k.startswith("grad_norm/")})
    fig, axes = plt.subplots(3 if norms else 2, 1, figsize=(7, 8.5 if norms else 6), sharex=True)
    top, bottom = axes[:2]
    top.plot(steps, [r.get("loss") for r in records], marker="o", ms=3, color="black", label="total (Eq. 12)")
    top.set_ylabel("weighted total")
    top.set_title(title)
    top.legend()
    for t in terms:
        bottom.plot(steps, [r.get(t) for r in records], marker="o", ms=3, label=t.replace("loss_", "L_"))
    axes[-1].set_xlabel("step")
    bottom.set_ylabel("loss term (unweighted)")
    if terms:
        bottom.legend()
    if norms:
        g = axes[2]
        g.plot(steps, [r.get("grad_norm") for r in records], marker="o", ms=3, color="black", label="total (all params)")
        for t in norms:
            g.plot(steps, [r.get(t) for r in records], marker="o", ms=3, label="L_" + t.split("/", 1)[1])
        g.set_ylabel("backbone gradient norm\n(weighted term, unclipped)")
        g.set_yscale("log")
        g.legend(fontsize=8)
    return _save(fig, path, 110)


def plot_sweep(sweep: dict, path, title: str, spread: tuple | None = None) -> Path:
    """mIoU against each loss weight (term -> {weight: mIoU}), log x axis labelled at the weights;
    `spread` = (mean, sd, n seeds) of the all-weights-1 row, drawn as a band: differences inside
    it are within seed noise."""
    plt = _pyplot()
    from matplotlib.ticker import NullFormatter

    fig, ax = plt.subplots(figsize=(6, 4))
    if spread is not None:
        m, sd, n = spread
        ax.axhspan(m - sd, m + sd, color="0.85", label=f"weights 1: mean ± sd, {n} seeds")
        ax.axhline(m, color="0.6", lw=0.8)
    weights = sorted({float(w) for pts in sweep.values() for w in pts})
    for term, pts in sweep.items():
        ws = sorted(pts, key=float)
        ax.plot([float(w) for w in ws], [pts[w] for w in ws], marker="o", label=f"L_{term}")
    ax.set_xscale("log")
    ax.set_xticks(weights, [f"{w:g}" for w in weights])
    ax.xaxis.set_minor_formatter(NullFormatter())  # no 3x10^-1-style minor labels
    ax.set_xlabel("loss weight (others at 1)")
    ax.set_ylabel("linear-probe mIoU (%)")
    ax.set_title(title)
    ax.legend()
    return _save(fig, path, 120)


def plot_budget(curves: dict, path, title: str, reference: tuple | None = None) -> Path:
    """The budget curve: LP mIoU (top) and the end-of-run L_vfm gap below chance (bottom)
    against pretraining steps, mean ± sd over seeds per row (curves: row -> {steps: {"lp",
    "gap"}}, ablation.budget_curves); reference = (mean, sd, label) drawn as a band (random init)."""
    plt = _pyplot()
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 6.5), sharex=True)
    for row, pts in curves.items():
        steps = sorted(pts)
        for ax, key in ((top, "lp"), (bottom, "gap")):
            xs = [n for n in steps if pts[n][key] is not None]
            if xs:
                ax.errorbar(xs, [pts[n][key]["mean"] for n in xs], yerr=[pts[n][key]["std"] for n in xs],
                            marker="o", ms=4, capsize=3, label=row)
    if reference is not None:
        mean, sd, label = reference
        top.axhspan(mean - sd, mean + sd, color="grey", alpha=0.25, label=label)
        top.axhline(mean, color="grey", lw=1)
    top.set_ylabel("LP mIoU (%)")
    top.set_title(title)
    top.legend(fontsize=8)
    bottom.set_ylabel("ln(rows) - L_vfm at the end (nats)")
    bottom.set_xlabel("pretraining steps")
    bottom.set_xscale("log")
    ticks = sorted({n for pts in curves.values() for n in pts})
    bottom.set_xticks(ticks, [str(n) for n in ticks])
    bottom.legend(fontsize=8)
    return _save(fig, path, 110)


def plot_per_class(classes: list, rows: dict, path, title: str, names: dict | None = None) -> Path:
    """A row x class heat map of IoU (%) with each cell's value written in it (rows: row ->
    (seeds, [IoU per class]), ablation.per_class_means); blank where no seed scored the class.
    Shows at a glance which classes a row's mIoU comes from."""
    import numpy as np

    plt = _pyplot()
    if not rows:
        raise ValueError("no per-class scores to plot")
    names = names or {}
    m = np.array([v for _, v in rows.values()], dtype=float)
    fig, ax = plt.subplots(figsize=(1.0 + 0.62 * len(classes), 1.4 + 0.42 * len(rows)))
    im = ax.imshow(np.ma.masked_invalid(m), cmap="viridis", vmin=0, vmax=100, aspect="auto")
    for i, j in np.ndindex(m.shape):
        if np.isfinite(m[i, j]):
            ax.text(j, i, f"{m[i, j]:.0f}", ha="center", va="center", fontsize=7,
                    color="white" if m[i, j] < 60 else "black")
    ax.set_xticks(range(len(classes)), classes, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(len(rows)), [f"{names.get(r, r)} (n={n})" for r, (n, _) in rows.items()], fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, label="IoU (%)", fraction=0.03)
    return _save(fig, path, 110)


def plot_orderings(checks: list[dict], path, title: str, names: dict | None = None) -> Path:
    """The paper's orderings as a forest plot (checks: ablation.orderings): per ordering, the
    paired difference here with its 95% interval (a dot alone for one seed), the paper's
    difference as a cross, and the zero line an ordering must clear to be reproduced."""
    plt = _pyplot()
    names = names or {}
    shown = [c for c in checks if c["diff"] is not None or c["single"] is not None]
    if not shown:
        raise ValueError("no ordering has a run on both sides yet")
    fig, ax = plt.subplots(figsize=(10.0, 1.0 + 0.38 * len(shown)))
    colour = {"reproduced": "tab:green", "reversed": "tab:red", "undecided": "tab:gray", "one seed": "tab:blue"}
    for i, c in enumerate(shown):
        d = c["diff"]
        if d is not None:
            ax.plot([d["lo"], d["hi"]], [i, i], color=colour[c["verdict"]], lw=2)
            ax.plot(d["mean"], i, "o", color=colour[c["verdict"]])
        else:
            ax.plot(c["single"], i, "o", mfc="none", color=colour[c["verdict"]])
        if c["paper"] is not None:
            ax.plot(c["paper"], i, "x", color="black")
    ax.axvline(0.0, color="black", lw=0.8)
    n = [c["diff"]["n"] if c["diff"] else 1 for c in shown]
    ax.set_yticks(range(len(shown)), [f"{names.get(c['low'], c['low'])} < {names.get(c['high'], c['high'])} (n={k}): "
                                      f"{c['verdict']}" for c, k in zip(shown, n)], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("higher row - lower row, mIoU (here: dot, 95% interval; x: the paper)")
    ax.set_title(title, fontsize=9)
    return _save(fig, path, 110)


def plot_ladder(scores: dict, chosen: dict, path, title: str, metric: str) -> Path:
    """The downstream evidence's fine-tuning ladders: one panel per label fraction, the score
    (%) against the fine-tuning budget, a line per model and seed (scores: "model@fraction" ->
    seed -> {steps: score}); each run's chosen budget (chosen: "model@fraction" -> seed ->
    (steps, converged)) ringed, filled when the stopping rule says converged."""
    plt = _pyplot()
    fracs = sorted({k.partition("@")[2] for k in scores}, key=lambda f: float(f.rstrip("%")))
    models = list(dict.fromkeys(k.partition("@")[0] for k in scores))
    if not fracs:
        raise ValueError("no fine-tuning results to plot")
    fig, axes = plt.subplots(1, len(fracs), figsize=(4.2 * len(fracs), 3.8), sharey=True, squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = ("-", "--", ":", "-.")
    for ax, frac in zip(axes[0], fracs):
        for mi, model in enumerate(models):
            for si, (seed, pts) in enumerate(sorted(scores.get(f"{model}@{frac}", {}).items())):
                steps = sorted(pts)
                c = colours[mi % len(colours)]
                ax.plot(steps, [pts[s] for s in steps], styles[si % len(styles)], marker="o", ms=3, color=c,
                        label=f"{model.replace('_', ' ')} seed {seed}")
                pick = chosen.get(f"{model}@{frac}", {}).get(seed)
                if pick and pick[0] in pts:
                    ax.plot([pick[0]], [pts[pick[0]]], "o", ms=10, mec=c, mfc=c if pick[1] else "none", alpha=0.6)
        ax.set_xscale("log")
        ticks = sorted({s for k, v in scores.items() if k.endswith(f"@{frac}") for p in v.values() for s in p})
        ax.set_xticks(ticks, [str(t) for t in ticks])
        ax.minorticks_off()
        ax.set_title(f"{frac} of the labels")
        ax.set_xlabel("fine-tuning steps")
    axes[0][0].set_ylabel(f"{metric} (%)")
    axes[0][-1].legend(fontsize=7)
    fig.suptitle(title + " (ringed: the budget chosen; filled: converged by the rule)", fontsize=9)
    return _save(fig, path, 110)
