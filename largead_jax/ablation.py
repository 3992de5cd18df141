"""Running the embedded ablation (configs/ablation.py defines its tables, rows and settings).

Each (table, row, seed) is one run: pretraining (none for the random-init rows) in a scratch
folder keyed by the config, then its evaluations (linear probing and few-shot fine-tuning on the
sources a table names), each written to the run's result file as soon as it is done. A killed
or interrupted ablation resumes where it stopped: finished evaluations are read back, a
pretraining resumes from its checkpoint. Result files are small JSON, so they can be kept (and
committed) while the scratch folder of checkpoints is thrown away. Used by experiments/ablation.py.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import numpy as np
from scipy import stats as sps

from .common.files import atomic_write_bytes
from .common.lock import hold
from .common.machine import describe, machine
from .common.fingerprint import fingerprint, flatten
from .downstream.features import random_backbone, reestimate_batch_stats
from .downstream.finetune import SegPredictor, finetune
from .downstream.label_fraction import fraction_subset
from .downstream.probe import evaluate_predictor, linear_probe
from .downstream.spec import DownstreamSpec
from .prepared.prepare import prepare
from .train.loop import pretrain
from .train.metric_log import read_metrics
from .train.objective import Objective


def prepare_data(config, dataset, progress: bool = True):
    """Prepare every source the rows read (they share one data section), before the first JAX
    computation of the process: the preparation workers are forked, and a fork of a process
    whose JAX threads run can deadlock."""
    c = config.copy_and_resolve_references()
    c.data.dataset_dir = str(dataset)
    return prepare(c, dataset, progress=progress)


# keys that name neither the run nor its evaluations: the downstream target (one run serves every
# target), where the data lie, and bookkeeping (a row resumed with another checkpoint interval or
# number of workers is the same run, as its checkpoints' fingerprints already say)
_NOT_RUN = ("probe.source", "downstream.fraction_mode", "data.dataset_dir", "data.prepare_workers",
            "pretrain.checkpoint_every", "pretrain.keep_checkpoints", "pretrain.prefetch", "pretrain.loader_workers",
            "finetune.checkpoint_every")


def run_key(config) -> str:
    """What makes two runs the same pretraining and evaluations: the config without _NOT_RUN."""
    return fingerprint({k: v for k, v in flatten(config).items() if k not in _NOT_RUN})


def _target(config, target: str, fraction_mode: str):
    c = config.copy_and_resolve_references()
    c.probe.source = target
    c.downstream.fraction_mode = fraction_mode
    return c


def _spec(config, root, target: str, fraction_mode: str) -> DownstreamSpec:
    return DownstreamSpec.of(_target(config, target, fraction_mode), root)


def evaluate(config, root, backbone, kind: str, target: str, fraction_mode: str, workdir, progress=False) -> dict:
    """One evaluation of a backbone ((params, batch_stats), or None = random init for "ft"):
    "lp" = linear probe on the target's train split, "ft" = few-shot fine-tuning on the
    label-fraction subset; both scored on the target's val split."""
    c = _target(config, target, fraction_mode)
    spec = DownstreamSpec.of(c, root)
    t = spec.target
    names = t.class_names
    if kind == "lp":
        r = linear_probe(spec, backbone[0], backbone[1], progress=progress)
        return {"miou": 100 * r["miou"], "per_class_iou": r["per_class_iou"], "probe_steps": r["probe_history"][-1][0],
                "probe_final_loss": r["probe_history"][-1][1]}
    if kind == "ft":
        train, val, stats = t.train, t.val, t.stats
        idx, frac = fraction_subset(train.items, float(c.downstream.label_fraction), fraction_mode)
        model, variables = finetune(spec, train, idx, stats, backbone, len(names), workdir, f"ft_{target}", progress)
        r = evaluate_predictor(SegPredictor(spec.model, model, variables).predict, (val[i] for i in range(len(val))),
                               stats, t.in_features, names)
        return {"miou": 100 * r["miou"], "per_class_iou": r["per_class_iou"], "label_fraction": frac}
    raise ValueError(f"unknown evaluation {kind!r}: 'lp' or 'ft'")


def _result(path: Path, evals) -> tuple[dict, list]:
    """A run's result file (or a new one) and the evaluations it still lacks."""
    res = json.loads(path.read_text()) if path.exists() else {"evals": {}, "cpu_s": 0.0, "wall_s": 0.0}
    return res, [(k, t) for k, t in evals if f"{k}_{t}" not in res["evals"]]


def run_row(config, scratch, dataset, evals, result_path, fraction_modes: dict, bn_reestimate: bool = False,
            progress: bool = False) -> dict:
    """Pretrain (unless the config enables no loss: a random-init row) and run `evals`
    ((kind, target) pairs), resuming; the result file gains each evaluation as it finishes.
    The run's scratch folder is held for the whole run (pretraining and evaluations), so a second
    sitting that reaches a run another one is doing gets WorkdirBusy at once and can skip it."""
    result_path = Path(result_path)
    res, todo = _result(result_path, evals)
    if not todo:
        return res
    config = config.copy_and_resolve_references()
    config.data.dataset_dir = str(dataset)
    key = run_key(config)
    work = Path(scratch) / "runs" / key
    with hold(work, what="another sitting runs this pretraining; skip it here or wait"):
        res, todo = _result(result_path, evals)  # read again: the sitting that held it may have finished it
        if todo:
            res["run_key"] = key
            _run(config, work, res, todo, result_path, fraction_modes, bn_reestimate, progress)
    return res


def _run(config, work, res, todo, result_path, fraction_modes, bn_reestimate, progress):
    def save():
        atomic_write_bytes(result_path, json.dumps(res, indent=1).encode())

    t0, c0 = time.perf_counter(), time.process_time()
    root = prepare(config, work, progress=False)
    if Objective.from_config(config).terms:
        state, last = pretrain(config, work, progress=progress)
        state = jax.device_get(state)
        backbone = state.backbone
        res.setdefault("pretrain", {"final_loss": last.get("loss"),
                                    "terms": {k: v for k, v in last.items() if k.startswith("loss_")},
                                    "records": [_kept(r) for r in read_metrics(work / "metrics.jsonl")],
                                    "machine": machine()})  # the one that finished it
    else:
        backbone = None
    res["cpu_s"] += time.process_time() - c0
    res["wall_s"] += time.perf_counter() - t0
    save()
    for kind, target in todo:
        t0, c0 = time.perf_counter(), time.process_time()
        bb = backbone
        if bb is None and (kind == "lp" or bn_reestimate):
            spec = _spec(config, root, target, fraction_modes[target])
            bb = random_backbone(spec)
            if bn_reestimate:
                bb = reestimate_batch_stats(spec, *bb)
        res["evals"][f"{kind}_{target}"] = {**evaluate(config, root, bb, kind, target, fraction_modes[target], work,
                                                       progress), "machine": machine()}
        res["cpu_s"] += time.process_time() - c0
        res["wall_s"] += time.perf_counter() - t0
        save()


def runs_by_machine(results: dict) -> dict:
    """{machine line: [run names]} from {run name: result file}: the machine that finished the
    pretraining, or (random init) the first evaluation's; "not recorded" for older files."""
    out = {}
    for name, r in results.items():
        m = r.get("pretrain", {}).get("machine") or next((e["machine"] for e in r.get("evals", {}).values()
                                                          if "machine" in e), None)
        out.setdefault(describe(m), []).append(name)
    return out


_KEPT = ("step", "loss", "grad_norm", "vfm_rows")


def _kept(record: dict) -> dict:
    """What a result file keeps of a logged pretraining step: losses, gradient norms (the total
    and each term's), L_vfm's rows and the pairs' shared segments."""
    return {k: v for k, v in record.items() if k in _KEPT or k.startswith(("loss_", "grad_norm/", "pairs/"))}


def vfm_gap(records: list[dict], tail: float = 0.2) -> float | None:
    """L_vfm's distance below chance at the end of a run: the mean over the logged steps of the
    run's last `tail` of ln(vfm_rows) - L_vfm (InfoNCE over R rows starts at ln R)."""
    rs = [r for r in records if "loss_vfm" in r and r.get("vfm_rows", 0) > 0]
    if not rs:
        return None
    last = rs[-1]["step"]
    end = [r for r in rs if r["step"] >= (1 - tail) * last] or rs[-1:]
    return float(np.mean([np.log(r["vfm_rows"]) - r["loss_vfm"] for r in end]))


# ------------------------------------------------------------------------------------ tables
def summarise(results: dict) -> dict:
    """row -> {"mean", "std", "n", "runs"} from row -> [mIoU per seed]."""
    return {row: {"mean": float(np.mean(v)), "std": float(np.std(v, ddof=1)) if len(v) > 1 else 0.0, "n": len(v),
                  "runs": [float(x) for x in v]} for row, v in results.items()}


def paired_difference(x: dict, ref: dict, level: float = 0.95) -> dict | None:
    """Mean of x[seed] - ref[seed] over the seeds both have, with its two-sided `level` interval
    (Student t with n - 1 degrees of freedom); None with fewer than two pairs."""
    seeds = sorted(set(x) & set(ref))
    if len(seeds) < 2:
        return None
    d = np.array([x[s] - ref[s] for s in seeds], np.float64)
    half = float(sps.t.ppf(0.5 + level / 2, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d)))
    return {"mean": float(d.mean()), "lo": float(d.mean() - half), "hi": float(d.mean() + half), "n": len(d)}


def table_cells(per_seed: dict, ref_row: str | None) -> dict:
    """per_seed: row -> column -> {seed: mIoU}  ->  row -> column -> summary with the paired
    difference to `ref_row` (None for the reference itself)."""
    out = {}
    for row, cols in per_seed.items():
        out[row] = {}
        for col, by_seed in cols.items():
            s = summarise({col: [by_seed[k] for k in sorted(by_seed)]})[col]
            ref = per_seed.get(ref_row, {}).get(col) if ref_row and row != ref_row else None
            s["diff"] = paired_difference(by_seed, ref) if ref else None
            out[row][col] = s
    return out


def drops(per_seed: dict, references: dict) -> dict:
    """How far each row falls below its reference, per column and seed (references: row ->
    reference row; per_seed: row -> column -> {seed: mIoU}) as rows "drop_<row>" of the same
    shape, over the seeds both have: orderings of drops compare two methods' losses paired by
    seed (Table "sensors": each method at p% misalignment against itself at 0%)."""
    out = {}
    for row, ref in references.items():
        cols = {}
        for col, runs in per_seed.get(row, {}).items():
            base = per_seed.get(ref, {}).get(col, {})
            common = sorted(set(runs) & set(base))
            if common:
                cols[col] = {s: base[s] - runs[s] for s in common}
        if cols:
            out[f"drop_{row}"] = cols
    return out


def orderings(per_seed: dict, pairs, column: str) -> list[dict]:
    """Each (low, high, paper) of `pairs` checked on the runs (per_seed: row -> column -> {seed:
    mIoU}): the paired difference high - low over the seeds both have, and its verdict:
    "reproduced" (the 95% interval above 0), "reversed" (below 0), "undecided" (it spans 0),
    "one seed" (no interval yet) or "not run"."""
    out = []
    for low, high, paper in pairs:
        lo_runs, hi_runs = (per_seed.get(r, {}).get(column, {}) for r in (low, high))
        common = sorted(set(lo_runs) & set(hi_runs))
        d = paired_difference(hi_runs, lo_runs)
        if d is not None:
            verdict = "reproduced" if d["lo"] > 0 else "reversed" if d["hi"] < 0 else "undecided"
        else:
            verdict = "one seed" if common else "not run"
        single = hi_runs[common[0]] - lo_runs[common[0]] if len(common) == 1 else None
        out.append({"low": low, "high": high, "paper": paper, "diff": d, "single": single, "verdict": verdict})
    return out


def format_orderings(checks: list[dict], names: dict, column: str) -> str:
    """Markdown of `orderings`: one line per ordering of the paper, its difference there and here."""
    lines = [f"| ordering | paper's Δ | Δ here, {column} [95%] | seeds | verdict |", "|---|---|---|---|---|"]
    for c in checks:
        d = c["diff"]
        here = (f"{d['mean']:+.2f} [{d['lo']:+.2f}, {d['hi']:+.2f}]" if d else
                f"{c['single']:+.2f}" if c["single"] is not None else "")
        n = d["n"] if d else (1 if c["single"] is not None else 0)
        paper = f"{c['paper']:+.2f}" if c["paper"] is not None else "-"
        lines.append(f"| {names.get(c['low'], c['low'])} < {names.get(c['high'], c['high'])} | {paper} | {here} | {n} "
                     f"| {c['verdict']} |")
    return "\n".join(lines)


def format_table(cells: dict, columns: list, names: dict, ref_name: str | None = None) -> str:
    """Markdown: per row and column `mean ± std (n)` (`value (n=1)` for one seed), and the paired
    difference to the reference row with its 95% interval."""
    head = "| row | " + " | ".join(columns) + " |"
    lines = [head, "|" + "---|" * (len(columns) + 1)]
    for row, cols in cells.items():
        parts = []
        for col in columns:
            s = cols.get(col)
            if s is None:
                parts.append("")
                continue
            # one seed has no spread: its value alone, no "± 0.00" that would read as a certainty
            cell = f"{s['mean']:.2f} ± {s['std']:.2f} (n={s['n']})" if s["n"] > 1 else f"{s['mean']:.2f} (n=1)"
            if s["diff"] is not None:
                d = s["diff"]
                cell += f"<br>Δ {d['mean']:+.2f} [{d['lo']:+.2f}, {d['hi']:+.2f}]"
            parts.append(cell)
        lines.append(f"| {names.get(row, row)} | " + " | ".join(parts) + " |")
    if ref_name:
        lines.append(f"\nΔ: paired difference to {ref_name} over the seeds both have, with its 95% interval "
                     "(Student t).")
    return "\n".join(lines)


def per_seed_table(per_seed: dict, column: str, names: dict) -> str:
    """Markdown: each row's run per seed in `column` (per_seed: row -> column -> {seed: mIoU}), an
    empty cell where a seed has not run, so a reader can see every number the means come from."""
    seeds = sorted({k for cols in per_seed.values() for k in cols.get(column, {})})
    if not seeds:
        return ""
    lines = ["| row | " + " | ".join(f"seed {k}" for k in seeds) + " |", "|---|" + "---|" * len(seeds)]
    for row, cols in per_seed.items():
        runs = cols.get(column, {})
        if runs:
            lines.append(f"| {names.get(row, row)} | " + " | ".join(f"{runs[k]:.2f}" if k in runs else "" for k in seeds)
                         + " |")
    return "\n".join(lines)


def budget_curves(per_seed: dict, gaps: dict, column: str = "lp_N") -> dict:
    """The budget table's curves: base row -> {steps: {"lp": summary, "gap": summary}} from its
    rows "<base>_<steps>" (per_seed: row -> column -> {seed: mIoU}; gaps: row -> {seed: L_vfm gap});
    rows without a step suffix (random init) are left out."""
    out = {}
    for row, cols in per_seed.items():
        base, _, steps = row.rpartition("_")
        if not steps.isdigit() or column not in cols:
            continue
        by_seed = cols[column]
        g = [v for v in gaps.get(row, {}).values() if v is not None]
        out.setdefault(base, {})[int(steps)] = {
            "lp": summarise({"x": [by_seed[k] for k in sorted(by_seed)]})["x"],
            "gap": summarise({"x": g})["x"] if g else None}
    return {b: dict(sorted(c.items())) for b, c in out.items()}


def chosen_budget(curve: dict, within: float = 1.0) -> int:
    """The smallest step count whose mean LP is within `within` mIoU of the next budget's (the
    rule of the embedded ablation's budget, fixed before its runs); the largest if none is."""
    steps = sorted(curve)
    for a, b in zip(steps, steps[1:]):
        if curve[b]["lp"]["mean"] - curve[a]["lp"]["mean"] <= within:
            return a
    return steps[-1]


def converged_budget(values: dict, within: float = 1.0) -> tuple[int | None, bool]:
    """(budget, converged) for one run's score at each fine-tuning budget {steps: score}: the
    smallest budget whose score the next budget's beats by less than `within` (a drop counts as
    converged); (the largest, False) when no pair of budgets run so far shows it, (None, False)
    for no budget. The downstream evidence's stopping rule (experiments/downstream_evidence.py),
    fixed before its runs."""
    steps = sorted(values)
    for a, b in zip(steps, steps[1:]):
        if values[b] - values[a] < within:
            return a, True
    return (steps[-1] if steps else None), False


def per_class_means(results: dict, column: str) -> tuple[list, dict]:
    """Per row, the mean over its seeds of each class's IoU (%) in `column` (results: row ->
    [result file dicts]): (classes, {row: (seeds, [mean per class, nan where no seed scored it])});
    rows without per-class scores in `column` are left out."""
    rows = {r: [x["evals"][column]["per_class_iou"] for x in rs if column in x["evals"]
                and "per_class_iou" in x["evals"][column]] for r, rs in results.items()}
    rows = {r: v for r, v in rows.items() if v}
    if not rows:
        return [], {}
    classes = list(next(iter(rows.values()))[0])
    out = {}
    for r, v in rows.items():
        out[r] = (len(v), [100 * float(np.mean([x[c] for x in v if x.get(c) is not None]))
                           if any(x.get(c) is not None for x in v) else float("nan") for c in classes])
    return classes, out


TERMS = ("vfm", "tmp", "p2s", "cdp", "ppkt")


def term_balance(results: dict) -> dict:
    """Per pretrained row (results: row -> [result file dicts]), the balance of Eq. 12's terms over
    its logged steps and seeds: each term's mean backbone gradient norm (before clipping), L_vfm's
    mean share of the summed norms (not of the update: the terms' gradients are not parallel), the
    L_vfm gap below chance at the end (vfm_gap, mean over seeds) and L_vfm's mean rows per step.
    Rows without records are left out."""
    out = {}
    for row, files in results.items():
        recs = [f["pretrain"]["records"] for f in files if f.get("pretrain", {}).get("records")]
        if not recs:
            continue
        flat = [r for rs in recs for r in rs]
        norms = {t: float(np.mean([r[f"grad_norm/{t}"] for r in flat if f"grad_norm/{t}" in r]))
                 for t in TERMS if any(f"grad_norm/{t}" in r for r in flat)}
        shares = [r["grad_norm/vfm"] / total for r in flat if "grad_norm/vfm" in r
                  for total in [sum(r.get(f"grad_norm/{t}", 0.0) for t in TERMS)] if total > 0]
        gaps = [g for g in (vfm_gap(rs) for rs in recs) if g is not None]
        rows = [r["vfm_rows"] for r in flat if r.get("vfm_rows")]
        out[row] = {"seeds": len(recs), "grad_norm": norms, "vfm_share": float(np.mean(shares)) if shares else None,
                    "vfm_gap": float(np.mean(gaps)) if gaps else None, "vfm_rows": float(np.mean(rows)) if rows else None}
    return out


def term_balance_table(balance: dict, names: dict) -> str:
    """Markdown of term_balance."""
    if not balance:
        return ""
    terms = [t for t in TERMS if any(t in b["grad_norm"] for b in balance.values())]
    lines = ["| row | seeds | " + " | ".join(f"\\|g_{t}\\|" for t in terms) + " | L_vfm's share | L_vfm gap (nats) | "
             "L_vfm rows |", "|---|---|" + "---|" * (len(terms) + 3)]

    def fmt(v, spec):
        return "" if v is None else format(v, spec)

    for row, b in balance.items():
        cells = [fmt(b["grad_norm"].get(t), ".2f") for t in terms]
        lines.append(f"| {names.get(row, row)} | {b['seeds']} | " + " | ".join(cells) +
                     f" | {fmt(b['vfm_share'], '.2f')} | {fmt(b['vfm_gap'], '.2f')} | {fmt(b['vfm_rows'], '.0f')} |")
    return "\n".join(lines)


def per_class_table(results: dict, column: str, names: dict) -> str:
    """Markdown of per_class_means: shows which classes a row's mIoU comes from."""
    classes, rows = per_class_means(results, column)
    if not rows:
        return ""
    lines = ["| row | n | " + " | ".join(classes) + " |", "|---|---|" + "---|" * len(classes)]
    for r, (n, means) in rows.items():
        lines.append(f"| {names.get(r, r)} | {n} | " + " | ".join(f"{m:.1f}" for m in means) + " |")
    return "\n".join(lines)


def sweep_series(sweep_runs: dict, reference_runs: dict, seed: int, column: str = "lp_N"):
    """The loss-weight sweep's curves, term -> {weight: mIoU}, from its rows ("<term>_<weight>" ->
    column -> {seed: mIoU}); the reference row (every weight 1: (g)) enters each curve at weight 1
    with its run of the sweep's seed. Also the reference's (mean, sd, n) over all its seeds, the
    seed-to-seed spread to read a one-seed sweep against (None with fewer than two seeds)."""
    curves = {}
    for row, cols in sweep_runs.items():
        term, w = row.rsplit("_", 1)
        if seed in cols.get(column, {}):
            curves.setdefault(term, {})[float(w)] = cols[column][seed]
    if seed in reference_runs:
        for pts in curves.values():
            pts[1.0] = reference_runs[seed]
    v = list(reference_runs.values())
    spread = (float(np.mean(v)), float(np.std(v, ddof=1)), len(v)) if len(v) > 1 else None
    return curves, spread
