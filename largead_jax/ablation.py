"""The embedded ablation (Tables "ablation" and "sensors"): which pretraining components help,
measured by linear probing on the embedded nuScenes-like validation scenes.

Rows follow the paper's table: (a) SLIC superpixels (SLidR), (b) + STC, (c) VFM superpixels
(SAM-like and SEEM-like), (d) VFM + STC, (e) VFM + P2S, (f) VFM + STC + P2S, (g) all + CDP over
the three embedded sources; plus random init and the misalignment rows (f at 1 / 5 / 10%).
Every row runs for each seed in its own folder (resumable: finished rows are read back), the
probe is the same for every row. Used by experiments/ablation.py.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .config_defaults import embedded_config

PROFILES = ("nuscenes_like", "kitti_like", "waymo_like")
TERMS = ("tmp", "p2s", "cdp")

# name -> (C2L superpixels, STC, P2S, CDP, misalignment %); None superpixels = random init
ROWS = {
    "random": (None, False, False, False, 0.0),
    "(a) SLIC": ("slic", False, False, False, 0.0),
    "(b) SLIC+STC": ("slic", True, False, False, 0.0),
    "(c) VFM-SAM": ("sam", False, False, False, 0.0),
    "(c) VFM-SEEM": ("seem", False, False, False, 0.0),
    "(d) VFM+STC": ("sam", True, False, False, 0.0),
    "(e) VFM+P2S": ("sam", False, True, False, 0.0),
    "(f) VFM+STC+P2S": ("sam", True, True, False, 0.0),
    "(g) all+CDP": ("sam", True, True, True, 0.0),
    "(f) misaligned 1%": ("sam", True, True, False, 1.0),
    "(f) misaligned 5%": ("sam", True, True, False, 5.0),
    "(f) misaligned 10%": ("sam", True, True, False, 10.0),
}

SETTINGS = {
    # CI: the smallest model and data, one seed, a two-point sweep of one weight
    "smoke": dict(seeds=(0,), sweep=(0.5,), sweep_terms=("tmp",), steps=2, arch="minkunet18", width=0.125,
                  scenes=(1, 1, 3), points=3000, image_hw=(48, 80), probe_steps=60),
    # about 70 minutes on 2 cores: three seeds, a small MinkUNet, a three-point sweep
    "quick": dict(seeds=(0, 1, 2), sweep=(0.25, 4.0), sweep_terms=TERMS, steps=40, arch="minkunet18", width=0.25,
                  scenes=(4, 2, 6), points=12000, image_hw=(96, 160), probe_steps=300),
    # the README's table, about 2 hours on 2 cores: as quick, with twice the pretraining
    "full": dict(seeds=(0, 1, 2), sweep=(0.25, 4.0), sweep_terms=TERMS, steps=80, arch="minkunet18", width=0.25,
                 scenes=(4, 2, 6), points=12000, image_hw=(96, 160), probe_steps=300),
    # the main job's model and data (about 6 hours on 2 cores; for a GPU)
    "paper_scale": dict(seeds=(0, 1, 2), sweep=(0.25, 0.5, 2.0, 4.0), sweep_terms=TERMS, steps=200,
                        arch="minkunet34", width=0.5, scenes=(6, 2, 8), points=30000, image_hw=(160, 288),
                        probe_steps=300),
}


def row_config(row: str, setting: str, seed: int = 0, weights: dict | None = None):
    sp, stc, p2s, cdp, mis = ROWS[row]
    s = SETTINGS[setting]
    c = embedded_config(PROFILES if cdp else PROFILES[:1], "smoke" if setting == "smoke" else None)
    tr, va, fr = s["scenes"]
    for src in c.data.sources.values():
        src.update(train_scenes=tr, val_scenes=va, frames_per_scene=fr)
    c.seed = int(seed)
    c.data.superpixels = ("slic", "sam", "seem")
    c.model.update(arch=s["arch"], width=s["width"])
    if setting == "smoke":
        c.model.buckets = (16384,) if not cdp else (32768,)
    c.pretrain.update(steps=s["steps"], image_hw=s["image_hw"], superpixels=sp or "sam", misalignment_percent=mis,
                      max_points_per_scan=s["points"] // (2 if cdp else 1), log_every=max(1, s["steps"] // 10),
                      checkpoint_every=max(1, s["steps"]))
    c.probe.update(steps=s["probe_steps"], source=PROFILES[0])
    c.loss.tmp.enabled, c.loss.p2s.enabled, c.loss.cdp.enabled = stc, p2s, cdp
    for k, w in (weights or {}).items():
        c.loss[k].weight = float(w)
    return c


def prepare_data(setting: str, dataset, progress: bool = True):
    """Prepare every source any row reads, before the first JAX computation of the process: the
    preparation workers are forked, and a fork of a process whose JAX threads run can deadlock."""
    from .data.prepare import prepare

    c = row_config("(g) all+CDP", setting)
    c.data.dataset_dir = str(dataset)
    return prepare(c, dataset, progress=progress)


def run_row(config, workdir, dataset, pretrained: bool = True, progress: bool = False) -> dict:
    """Pretrain (resuming) in `workdir` on the shared `dataset`, then probe; result cached in
    workdir/result.json."""
    import jax

    from .data.prepare import prepare
    from .eval.linear_probe import linear_probe, probe_classes, random_backbone
    from .train.pretrain import pretrain

    workdir = Path(workdir)
    done = workdir / "result.json"
    if done.exists():
        return json.loads(done.read_text())
    config = config.copy_and_resolve_references()
    config.data.dataset_dir = str(dataset)
    root = prepare(config, workdir, progress=progress)
    if pretrained:
        state, last = pretrain(config, workdir, progress=progress)
        state = jax.device_get(state)
        params, stats = state["params"]["backbone"], state["batch_stats"]["backbone"]
    else:
        params, stats = random_backbone(config, root)
        last = {}
    r = linear_probe(config, root, params, stats, probe_classes(config)[0], progress=progress, seed=int(config.seed))
    out = {"miou": 100 * r["miou"], "per_class_iou": r["per_class_iou"], "final_loss": last.get("loss"),
           "terms": {k: v for k, v in last.items() if k.startswith("loss_")}}
    workdir.mkdir(parents=True, exist_ok=True)
    done.write_text(json.dumps(out, indent=1))
    return out


def summarise(results: dict) -> dict:
    """row -> {"mean", "std", "n", "runs"} from row -> [mIoU per seed]."""
    return {row: {"mean": float(np.mean(v)), "std": float(np.std(v, ddof=1)) if len(v) > 1 else 0.0, "n": len(v),
                  "runs": [float(x) for x in v]} for row, v in results.items()}


def format_table(summary: dict) -> str:
    """The paper's ablation layout: component check marks, then LP mIoU (mean +- std over seeds)."""
    lines = [f"| {'row':<20} | C2L | VFM | STC | P2S | CDP | misalign | LP mIoU (mean ± std, n) |",
             "|" + "-" * 22 + "|-----|-----|-----|-----|-----|----------|-------------------------|"]
    for row, s in summary.items():
        sp, stc, p2s, cdp, mis = ROWS[row]
        mark = lambda b: " ✓ " if b else "   "  # noqa: E731
        lines.append(f"| {row:<20} | {mark(sp is not None)} | {mark(sp in ('sam', 'seem'))} | {mark(stc)} | "
                     f"{mark(p2s)} | {mark(cdp)} | {f'{mis:g}%' if mis else '':>8} | "
                     f"{s['mean']:6.2f} ± {s['std']:4.2f} (n={s['n']})      |")
    return "\n".join(lines)


def plot_sweep(sweep: dict, path, title: str) -> None:
    """mIoU against each loss weight (term -> {weight: mIoU}), log x axis labelled at the weights."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    fig, ax = plt.subplots(figsize=(6, 4))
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
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
