# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Detection and panoptic evidence: pretraining seeds, fine-tuning to convergence
#
# Per task (detection: CenterPoint on a VoxelNet; panoptic: the MinkUNet with its offset branch)
# and per seed s: pretrain once with seed s, then fine-tune the pretrained and the random-init
# model (seed s too) at each label fraction with a ladder of step budgets, until the stopping rule
# of configs/evidence_run.py says each has converged. The tables give each model at its chosen
# budget, and the pretrained model's difference to random init paired by seed (so the spread is
# the pretraining's and the fine-tuning's together, not one checkpoint's). A seed whose ladder
# still climbs (neither converged nor at the last budget) stays out of that table: its top rung so
# far is no end point; a second table compares every seed at each budget it has run.
#
#     python experiments/downstream_evidence.py --config configs/evidence_run.py:full
#
# Resumable: each (task, seed, budget, label fraction) leaves RESULTS/<task>/seed<s>_steps<B>_<f>pct.json
# (both models of the fraction: the pair stays on one machine, which the file records), which a
# later sitting reads back instead of rerunning; the pretraining and fine-tuning checkpoints under
# the scratch folder resume a run killed midway. With `split_units`, a unit longer than the time
# left starts anyway and is stopped at `stop_by_s` with a checkpoint of the step it is at; the next
# sitting resumes it there (its result file sums the sittings' times). A fraction stops climbing
# once both its models have converged. Each pretraining a sitting runs is recorded in RESULTS/<task>/pretraining.json
# (seed, final loss, time, machine), which also feeds the next sitting's time estimates.

# %%
import functools
import json
import os
import tempfile
import threading
import time
from pathlib import Path

from largead_jax.ablation import converged_budget, format_table, table_cells
from largead_jax.common.cli import config_from_file, notebook_config
from largead_jax.common.machine import describe, machine
from largead_jax.main import enable_compilation_cache, run
from largead_jax.train.stop_request import StopRequested, request_stop
from largead_jax.viz.curves import plot_ladder

ROOT = Path(__file__).resolve().parents[1] if "__file__" in globals() else Path.cwd().parent
C = notebook_config(str(ROOT / "configs" / "evidence_run.py"))
RESULTS = Path(C.results) if C.results else ROOT / "docs" / "evidence" / C.setting if C.setting == "full" else \
    Path(tempfile.mkdtemp(prefix="largead_evidence_results_"))
SCRATCH = Path(C.scratch or f"/tmp/largead_evidence_{C.setting}")
TASKS = [t for t in C.tasks.split(",") if t]
SEEDS = [int(s) for s in C.seeds.split(",") if s]
BUDGETS = [int(b) for b in C.budgets.split(",") if b]
METRICS = {"detection": ("mAP", "NDS"), "panoptic": ("PQ", "mIoU")}   # the first decides the budget


def job_config(task: str, seed: int):
    c = config_from_file(getattr(C, task), ROOT)
    c.seed = seed
    c.data.dataset_dir = str(SCRATCH / "data" / task)  # one prepared copy per task, shared by its seeds
    return c


def pretrain_record(task: str) -> Path:
    """Every pretraining a sitting ran for the task (seed, wall and CPU time, final loss, machine):
    what the tables' seeds are, and what the next sitting's stop_by_s estimate reads."""
    return RESULTS / task / "pretraining.json"


def pretrainings(task: str) -> list:
    return json.loads(pretrain_record(task).read_text())["runs"] if pretrain_record(task).exists() else []


def spent(t0: float, c0: float) -> dict:
    """Wall and CPU seconds since (perf_counter, process_time) t0, c0, with the machine that spent them."""
    return {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0, "machine": machine()}


def pretrain_dir(task: str, seed: int) -> Path:
    return SCRATCH / task / f"pretrain_seed{seed}"


@functools.cache  # once per sitting: a finished pretraining re-run would still load, compile and draw
def pretrained(task: str, seed: int) -> Path:
    """The checkpoints of the task's pretraining with `seed` (pretrained here, or resumed)."""
    work = pretrain_dir(task, seed)
    resumed = work.exists()
    checked = (work / "finished").exists()  # finished by an earlier sitting: loaded and checked, nothing trained
    c = job_config(task, seed)
    c.job = "pretrain"
    # the tables fine-tune; the main job's linear probe of three backbones would cost minutes per
    # seed and sitting (a finished pretraining is run again each sitting: its checkpoint checks)
    c.probe.enabled = False
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        last = run(c, work)["pretrain"]
    except StopRequested as e:  # the sitting's deadline: kept as such, resumed by the next sitting
        record_pretraining(task, {"seed": seed, "steps": e.step, "stopped": True, "resumed": resumed,
                                  **spent(t0, c0)})
        raise
    record_pretraining(task, {"seed": seed, "steps": last.get("step"), "loss": last.get("loss"), "resumed": resumed,
                              "checked": checked, **spent(t0, c0)})
    (work / "finished").write_text("")  # this scratch holds the whole pretraining: no estimate for it
    return work / "checkpoints"


def record_pretraining(task: str, rec: dict) -> None:
    runs = pretrainings(task)
    pretrain_record(task).parent.mkdir(parents=True, exist_ok=True)
    pretrain_record(task).write_text(json.dumps({"runs": runs + [rec]}, indent=1, default=str))


def is_check(runs: list, i: int) -> bool:
    """Whether runs[i] is a sitting's check of a pretraining an earlier sitting had finished (its
    checkpoint loaded, nothing trained). Records before the "checked" field: a resumed run whose
    seed's previous record finished with the same steps."""
    r = runs[i]
    if "checked" in r:
        return bool(r["checked"])
    before = [p for p in runs[:i] if p["seed"] == r["seed"]]
    return bool(r.get("resumed")) and bool(before) and not before[-1].get("stopped") \
        and before[-1].get("steps") == r.get("steps")


def pretraining_lines(runs: list) -> list:
    """One line per pretraining that trained (from nothing, or resumed after a stop); the later
    sittings' checks of a finished one are counted on its line, with their time."""
    lines, checks, latest = [], {}, {}   # line index -> check wall times; seed -> its latest line
    for i, r in enumerate(runs):
        if is_check(runs, i) and r["seed"] in latest:
            checks.setdefault(latest[r["seed"]], []).append(float(r["wall_s"]))
            continue
        latest[r["seed"]] = len(lines)
        lines.append(f"seed {r['seed']}: " + (f"stopped by stop_by_s after step {r['steps']}, " if r.get("stopped") else
                                             f"{r['steps']} steps, final loss {float(r['loss']):.4f}, ")
                     + f"{r['wall_s'] / 60:.1f} min{' (resumed)' if r.get('resumed') else ''} on {describe(r['machine'])}")
    for j, walls in checks.items():
        lines[j] += (f"; checked by {len(walls)} later sitting{'s' * (len(walls) > 1)} "
                     f"({sum(walls) / 60:.1f} min: loaded, nothing trained)")
    return lines


T0 = time.perf_counter()


def fractions(task: str) -> list:
    """The label fractions (%) to fine-tune at: C.fractions, or the task's job's."""
    return [float(f) for f in C.fractions.split(",") if f] if C.fractions else \
        [float(f) for f in getattr(job_config(task, 0), task).fractions]


def result_file(task: str, seed: int, steps: int, frac: float) -> Path:
    return RESULTS / task / f"seed{seed}_steps{steps}_{frac:g}pct.json"


def on_disk(task: str, seed: int, steps: int, frac: float) -> tuple[dict, int]:
    """(the result of one fine-tuning unit, or {}; how many fractions its file holds). Files of the
    first sitting, seed<s>_steps<B>.json, hold every fraction of a rung: read as each fraction's."""
    one = result_file(task, seed, steps, frac)
    if one.exists():
        return json.loads(one.read_text()), 1
    rung = RESULTS / task / f"seed{seed}_steps{steps}.json"
    if rung.exists():
        res = json.loads(rung.read_text())
        models = res.get("models", {})
        mine = {k: v for k, v in models.items() if k.endswith(f"@{frac:g}%")}
        if mine:
            return {**res, "models": mine}, len({k.partition("@")[2] for k in models})
    return {}, 0


def estimate_s(task: str, seed: int, steps: int, frac: float) -> float:
    """A unit's expected wall time: the same fraction's largest smaller budget of this seed on disk,
    scaled by the steps (per fraction where that file held several); else the same unit of another
    seed; 0 if neither. Plus the seed's pretraining where this scratch lacks it: the longest
    pretraining on record that started from nothing."""
    est = 0.0
    for b in [b for b in BUDGETS if b < steps][::-1]:
        prev, n = on_disk(task, seed, b, frac)
        if prev:
            est = float(prev.get("wall_s", 0.0)) / n * steps / b
            break
    else:
        others = [on_disk(task, s, steps, frac) for s in seeds_on_disk(task) if s != seed]
        est = max([float(r.get("wall_s", 0.0)) / n for r, n in others if r], default=0.0)
    if not (pretrain_dir(task, seed) / "finished").exists():
        est += max([float(r["wall_s"]) for r in pretrainings(task) if not r.get("resumed") and not r.get("stopped")],
                   default=0.0)
    return est


def seeds_on_disk(task: str) -> list:
    """The seeds with any result file of the task (for another seed's estimate)."""
    names = [p.name for p in (RESULTS / task).glob("seed*_steps*.json")]
    return sorted({int(n[4:n.index("_")]) for n in names})


def fits(task: str, seed: int, steps: int, frac: float) -> bool:
    """Whether a unit (with the seed's pretraining, where not yet here) may start under C.stop_by_s."""
    if not C.stop_by_s:
        return True
    est, left = estimate_s(task, seed, steps, frac), C.stop_by_s - (time.perf_counter() - T0)
    if est < left:
        return True
    if C.split_units and left >= C.split_min_s:
        print(f"{task} seed {seed}: the {steps}-step fine-tuning at {frac:g}% (estimated {est:.0f} s) starts with "
              f"{left:.0f} s left before stop_by_s, where it stops with a checkpoint for the next sitting", flush=True)
        return True
    print(f"{task} seed {seed}: the {steps}-step fine-tuning at {frac:g}% (estimated {est:.0f} s) does not fit in "
          f"the {max(left, 0):.0f} s left before stop_by_s; left for the next sitting", flush=True)
    return False


def sittings_file(unit: Path) -> Path:
    """The times of a unit's earlier sittings that stop_by_s stopped: its result file sums them."""
    return unit / "stopped_sittings.json"


def earlier_sittings(unit: Path) -> list:
    return json.loads(sittings_file(unit).read_text()) if sittings_file(unit).exists() else []


def finetuned(task: str, seed: int, steps: int, frac: float) -> tuple[dict, int]:
    """The job's eval.json of both models at one label fraction and budget (one unit: the pair
    of pretrained and random init stays on one machine), read back when an earlier sitting left it;
    with how many fractions its file holds."""
    res, n = on_disk(task, seed, steps, frac)
    if res or not C.run or not fits(task, seed, steps, frac):
        return res, n
    try:
        ckpt = pretrained(task, seed)
    except StopRequested:
        return {}, 0
    c = job_config(task, seed)
    getattr(c, task).fractions = (frac,)
    c.downstream.update(checkpoint=str(ckpt), compare_random=True)
    c.finetune.update(steps=steps, checkpoint_every=steps, log_every=max(1, steps // 10))
    unit = SCRATCH / task / f"seed{seed}_steps{steps}_{frac:g}pct"
    before = earlier_sittings(unit)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        res = run(c, unit)["eval"]
    except StopRequested as e:
        unit.mkdir(parents=True, exist_ok=True)
        sittings_file(unit).write_text(json.dumps(before + [spent(t0, c0)], indent=1, default=str))
        print(f"{task} seed {seed}, {steps} steps at {frac:g}%: {e}", flush=True)
        return {}, 0
    sit = before + [spent(t0, c0)]
    res = {**res, "wall_s": sum(x["wall_s"] for x in sit), "cpu_s": sum(x["cpu_s"] for x in sit), "steps": steps,
           "machine": machine(), **({"sittings": sit} if len(sit) > 1 else {})}
    out = result_file(task, seed, steps, frac)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1, default=str))
    return res, 1


def primary(res: dict, task: str) -> dict:
    """model@fraction -> the deciding score in % of one result."""
    return {k: 100 * float(r[METRICS[task][0]]) for k, r in res.get("models", {}).items()}


def finished(steps: int, converged: bool) -> bool:
    """Whether a model's ladder at one fraction and seed has ended: converged by the rule, or at the last budget."""
    return converged or steps == BUDGETS[-1]


def ladder(task: str, seed: int) -> dict:
    """steps -> {"models": model@fraction -> scores, "cpu_s"}: up the budgets, breadth first
    (every fraction at one budget before the next budget), each fraction until both its models
    have converged."""
    done, climbing = {}, fractions(task)
    for steps in BUDGETS:
        for frac in list(climbing):
            res, n = finetuned(task, seed, steps, frac)
            if not res:
                climbing.remove(frac)   # not run (stop_by_s, or run=False): no higher budget either
                continue
            rung = done.setdefault(steps, {"models": {}, "cpu_s": 0.0})
            rung["models"].update(res["models"])
            rung["cpu_s"] += float(res.get("cpu_s", 0.0)) / n
            keys = list(res["models"])
            if all(converged_budget({b: primary(r, task)[k] for b, r in done.items() if k in r["models"]},
                                    C.within)[1] for k in keys):
                climbing.remove(frac)
        if not climbing:
            break
    return done


# %%
if __name__ == "__main__":
    enable_compilation_cache()
    os.environ.setdefault("LARGEAD_PROGRESS_INTERVAL", "60")
    if C.split_units and C.stop_by_s:  # the deadline: every training loop stops at its next step, checkpointed
        timer = threading.Timer(max(0.0, C.stop_by_s - (time.perf_counter() - T0)), request_stop)
        timer.daemon = True   # a sitting that ends first does not wait for it
        timer.start()
    summary, md = {"setting": C.setting, "budgets": BUDGETS, "within": C.within, "tasks": {}}, []
    RESULTS.mkdir(parents=True, exist_ok=True)
    for task in TASKS:
        per_seed, chosen = {}, {}   # model -> column -> {seed: value}; "model@frac" -> {seed: (steps, converged)}
        scores = {}                 # "model@frac" -> {seed: {steps: primary score}}
        by_budget = {}              # steps -> model -> column -> {seed: value}: every rung run
        cpu = 0.0
        for seed in SEEDS:
            runs = ladder(task, seed)
            cpu += sum(r.get("cpu_s", 0.0) for r in runs.values())
            for b, r in runs.items():
                for key, res in r["models"].items():
                    model, _, frac = key.partition("@")
                    for metric in METRICS[task]:
                        by_budget.setdefault(b, {}).setdefault(model, {}).setdefault(f"{metric} @ {frac}", {})[seed] = \
                            100 * float(res[metric])
            for key in dict.fromkeys(k for r in runs.values() for k in r["models"]):
                scores.setdefault(key, {})[seed] = {b: primary(r, task)[key] for b, r in runs.items() if key in r["models"]}
                steps, ok = converged_budget(scores[key][seed], C.within)
                chosen.setdefault(key, {})[seed] = (steps, ok)
                if not finished(steps, ok):
                    continue  # its ladder still climbs: its top rung so far is no end point to pool with finished seeds
                model, _, frac = key.partition("@")
                for metric in METRICS[task]:
                    col = f"{metric} @ {frac}"
                    per_seed.setdefault(model, {}).setdefault(col, {})[seed] = by_budget[steps][model][col][seed]
        if not scores:
            summary["tasks"][task] = {"cells": {}, "chosen_budget": {}, "cpu_s_fine_tuning": 0.0}
            md.append(f"### {task}\n\nNo fine-tuning of this task has finished yet.\n")
            print(md[-1])
            continue
        names = {"random_init": "random init"}
        cells = table_cells(per_seed, "random_init" if "random_init" in per_seed else None)
        per_budget = {str(b): table_cells(m, "random_init" if "random_init" in m else None)
                      for b, m in sorted(by_budget.items())}
        columns = sorted({c for m in by_budget.values() for cols in m.values() for c in cols},
                         key=lambda c: (float(c.split("@ ")[1].rstrip("%")), c))
        budgets = {k: {str(s): {"steps": b, "converged": ok} for s, (b, ok) in v.items()} for k, v in chosen.items()}
        summary["tasks"][task] = {"cells": cells, "cells_per_budget": per_budget, "chosen_budget": budgets,
                                  "cpu_s_fine_tuning": cpu}
        state = {(True, True): "", (False, True): " (not converged)",
                 (False, False): " so far (still climbing: not in the table above)"}
        lines = [f"{k}: " + ", ".join(f"seed {s} {b} steps{state[ok, finished(b, ok)]}"
                                      for s, (b, ok) in sorted(v.items())) for k, v in sorted(chosen.items())]
        rows = {f"{names.get(m, m)}, {b} steps": cols for b, cb in per_budget.items() for m, cols in cb.items()}
        table = (format_table(cells, columns, names, "random init" if "random_init" in per_seed else None)
                 if per_seed else "No seed's ladder has finished yet (every fraction converged, or at the last "
                                  "budget): the table per budget is below.")
        pre_lines = pretraining_lines(pretrainings(task))
        md.append(f"### {task}\n\nEach model at its chosen budget, over the seeds whose ladder has finished:\n\n" + table
                  + "\n\nChosen fine-tuning budgets:\n\n" + "\n".join(f"- {ln}" for ln in lines) + "\n"
                  + "\nPer budget, over every seed that has run it (like for like while ladders climb):\n\n"
                  + format_table(rows, columns, {}, "random init at the same budget"
                                 if any("random_init" in m for m in by_budget.values()) else None) + "\n"
                  + ("\nPretrainings run by the sittings (`pretraining.json`):\n\n" + "\n".join(f"- {ln}" for ln in pre_lines) + "\n"
                     if pre_lines else ""))
        plot_ladder(scores, chosen, RESULTS / f"{task}_ladder.png", f"{task}: {METRICS[task][0]} per fine-tuning budget",
                    METRICS[task][0])
        md[-1] += f"\n![{task}: score per fine-tuning budget]({task}_ladder.png)\n"
        print(md[-1])
    (RESULTS / "summary.json").write_text(json.dumps(summary, indent=1))
    (RESULTS / "evidence.md").write_text("\n".join(md))
    print(f"tables in {RESULTS / 'evidence.md'}")
