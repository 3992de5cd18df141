# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # The embedded ablation
#
# The paper's Tables "ablation", "sources" and "sensors" and a loss-weight sweep on the embedded
# procedural scenes (configs/ablation.py defines the rows, the protocol and the settings). Each
# (table, row, seed) is pretrained and evaluated by linear probing and few-shot fine-tuning;
# rows are compared by their paired difference to a reference row over the same seeds.
#
# Run as a script or open with jupytext:
#
#     python experiments/ablation.py --config configs/ablation_run.py:full   # smoke (CI) | full (docs/results/ablation.md's)
#
# Its settings (configs/ablation_run.py): results = folder of the per-run result files and the
# tables (default docs/ablation/<setting> for full, a temporary folder for smoke: keep them, they
# are the evidence); scratch = prepared data and checkpoints (default /tmp/largead_ablation_<setting>);
# tables = comma-separated tables to run (default all); seeds = comma-separated seeds to run
# (default each table's seeds; the others' finished runs still enter the tables); run=False runs
# nothing and builds the tables from the result files there are.
# A killed run resumes: finished evaluations are read back from the results folder.

# %%
import json
import tempfile
import time
from pathlib import Path

from largead_jax import ablation
from largead_jax.common.cli import load_module, notebook_config
from largead_jax.common.lock import WorkdirBusy
from largead_jax.main import enable_compilation_cache
from largead_jax.viz.curves import plot_budget, plot_orderings, plot_per_class, plot_sweep

HERE = Path(__file__).resolve().parent if "__file__" in globals() else Path.cwd()
configs = load_module(HERE.parent / "configs" / "ablation.py", "ablation_config")  # the tables, rows and settings

C = notebook_config(str(HERE.parent / "configs" / "ablation_run.py"))  # --config configs/ablation_run.py:full ...
SETTING = C.setting
S = configs.SETTINGS[SETTING]
RESULTS = Path(C.results) if C.results else HERE.parent / "docs" / "ablation" / SETTING if SETTING == "full" else \
    Path(tempfile.mkdtemp(prefix="largead_ablation_results_"))
SCRATCH = Path(C.scratch or f"/tmp/largead_ablation_{SETTING}")
TABLES = [t for t in (C.tables or ",".join(configs.TABLES)).split(",") if t]
RUN = bool(C.run)
SEEDS = [int(s) for s in str(C.seeds).split(",") if s] or None
ROWS = [r for r in str(C.rows).split(",") if r] or None
if ROWS is not None and not set(ROWS) <= {r for t in TABLES for r in configs.rows(SETTING, t)}:
    raise SystemExit(f"--config.rows={C.rows}: not rows of the tables {TABLES} in setting {SETTING!r} "
                     f"({ {t: configs.rows(SETTING, t) for t in TABLES} })")
DATA = SCRATCH / "data"


def config(table, row, seed):
    return configs.get_config(f"setting={SETTING},table={table},row={row},seed={seed}")


enable_compilation_cache()
if RUN:
    ablation.prepare_data(config("ablation", "g", 0), DATA)  # every source, before any JAX computation
print(f"setting {SETTING}; results {RESULTS}; scratch {SCRATCH}; tables {TABLES}")

# %% [markdown]
# ## The runs
# Seed-major across the tables (seed 0 of every table, then seed 1, ...), so that an
# interrupted ablation leaves complete pairs to compare in every table.

# %%
t0 = time.perf_counter()
per_seed = {}   # table -> row -> column -> {seed: mIoU}
busy = []       # (table, row, seed) that another sitting held
order = [(seed, table) for seed in sorted({s for t in TABLES for s in S["seeds"][t]}) for table in TABLES
         if seed in S["seeds"][table]]  # seed 0 of every table first: complete pairs across tables early
for seed, table in order:
    for row in configs.rows(SETTING, table):
        path = RESULTS / table / f"{row}_seed{seed}.json"
        if not RUN or (SEEDS is not None and seed not in SEEDS) or (ROWS is not None and row not in ROWS):
            if not path.exists():  # tables still get every finished run
                continue
            r = json.loads(path.read_text())
        else:
            try:
                r = ablation.run_row(config(table, row, seed), SCRATCH, DATA, configs.evals(SETTING, table, row, seed),
                                     path, configs.FRACTION_MODE, bn_reestimate=row == "random_bn")
            except WorkdirBusy as e:  # another sitting runs it: go on with the next run
                busy.append((table, row, seed))
                print(f"{table:<9} {row:<10} seed {seed}: skipped, {e}")
                if not path.exists():
                    continue
                r = json.loads(path.read_text())
        for col, ev in r["evals"].items():
            per_seed.setdefault(table, {}).setdefault(row, {}).setdefault(col, {})[seed] = ev["miou"]
        cols = ", ".join(f"{c} {ev['miou']:.2f}" for c, ev in r["evals"].items())
        print(f"{table:<9} {row:<10} seed {seed}: {cols}  ({time.perf_counter() - t0:.0f} s so far)")

# %% [markdown]
# ## Tables

# %%
REFS = {"ablation": "a", "sources": "N", "sensors": None, "sweep": None, "budget": "random"}
COLUMNS = {t: [f"{k}_{s}" for k, s in configs.evals(SETTING, t)] for t in configs.TABLES}
md, summary = [], {}
for table in TABLES:
    if table == "sensors":  # each method against itself without misalignment
        cells = {}
        for method in ("f", "ppkt"):
            rows = {r: v for r, v in per_seed.get(table, {}).items() if r.startswith(method + "_")}
            cells.update(ablation.table_cells(rows, f"{method}_0"))
    else:
        cells = ablation.table_cells(per_seed.get(table, {}), REFS[table])
    summary[table] = cells
    ref = REFS[table]
    text = ablation.format_table(cells, COLUMNS[table], configs.NAMES,
                                 configs.NAMES.get(ref, ref) if ref else ("the same method at 0%" if table == "sensors"
                                                                          else None))
    md.append(f"### {table}\n\n{text}\n")
    for col in COLUMNS[table]:
        runs = ablation.per_seed_table(per_seed.get(table, {}), col, configs.NAMES)
        if runs:
            md.append(f"Every run, {col}:\n\n{runs}\n")
    here = per_seed.get(table, {})
    runs_and_drops = {**here, **ablation.drops(here, configs.DROPS.get(table, {}))}  # "sensors" compares drops
    for col, pairs in configs.ORDERINGS.get(table, {}).items():
        checks = ablation.orderings(runs_and_drops, pairs, col)
        picture = ""
        if any(c["diff"] is not None or c["single"] is not None for c in checks):
            png = plot_orderings(checks, RESULTS / f"{table}_{col}_orderings.png",
                                 f"{table} ({SETTING}): the paper's orderings, {col}", configs.NAMES)
            picture = f" ([picture]({png.name}))"
        md.append(f"The paper's orderings{picture} (paper's Δ '-': no number in the paper: a control, or an ordering "
                  f"it states in words), paired by seed ({col}); verdict from the 95% interval of the paired "
                  "difference:\n\n"
                  + ablation.format_orderings(checks, configs.NAMES, col) + "\n")
    runs = {tuple(p.stem.rsplit("_seed", 1)): json.loads(p.read_text())  # (row, seed) -> result file, read once
            for p in sorted((RESULTS / table).glob("*_seed*.json"))}
    files = {r: [v for (row, _), v in runs.items() if row == r] for r in per_seed.get(table, {})}
    for col in [c for c in COLUMNS[table] if c.startswith("lp_")]:
        pc = ablation.per_class_table(files, col, configs.NAMES)
        if pc:
            png = plot_per_class(*ablation.per_class_means(files, col), RESULTS / f"{table}_{col}_per_class.png",
                                 f"{table} ({SETTING}): per-class IoU, {col}, mean over seeds", configs.NAMES)
            md.append(f"Per-class IoU (%), {col}, mean over seeds ([picture]({png.name})):\n\n{pc}\n")
    balance = ablation.term_balance(files)
    if balance:
        md.append("Balance of the terms over the logged pretraining steps and seeds: each term's mean backbone "
                  "gradient norm before clipping, L_vfm's mean share of their sum, L_vfm's gap below chance "
                  "(ln rows - L_vfm) at the end, L_vfm's rows per step:\n\n"
                  + ablation.term_balance_table(balance, configs.NAMES) + "\n")
    by_machine = ablation.runs_by_machine({f"{row} seed {seed}": v for (row, seed), v in runs.items()})
    if by_machine:  # XLA's code depends on the CPU: runs paired by seed across machines differ by more than the seed
        md.append("Machines (the one that finished each pretraining):\n\n"
                  + "\n".join(f"- {m}: {', '.join(names)}" for m, names in by_machine.items()) + "\n")
    print("\n".join(md[-2:]))

# %% [markdown]
# ## Loss-weight sweep (row g, LP on N)

# %%
sweep = {}
if "sweep" in per_seed:  # (g) at weight 1 read from its result files: the ablation table need not run in this sitting
    g_evals = {int(p.stem.rsplit("seed", 1)[1]): json.loads(p.read_text())["evals"]
               for p in (RESULTS / "ablation").glob("g_seed*.json")}
    g_runs = {seed: e["lp_N"]["miou"] for seed, e in g_evals.items() if "lp_N" in e}
    sweep, spread = ablation.sweep_series(per_seed["sweep"], g_runs, S["seeds"]["sweep"][0])
    plot_sweep(sweep, RESULTS / "weight_sweep.png", f"embedded ablation, weight sweep ({SETTING}), LP on N, "
               f"seed {S['seeds']['sweep'][0]}", spread)

# %% [markdown]
# ## Budget curve (random init, (a) SLIC, (c) SAM; LP on N)
# The table's budget: the smallest step count at which (a)'s LP is within 1 mIoU of the next
# budget's (ablation.chosen_budget), a rule fixed before the runs.

# %%
budget = {}
if "budget" in per_seed:
    gaps = {}
    for p in (RESULTS / "budget").glob("*_seed*.json"):
        row, seed = p.stem.rsplit("_seed", 1)
        gaps.setdefault(row, {})[int(seed)] = ablation.vfm_gap(json.loads(p.read_text()).get("pretrain", {})
                                                               .get("records", []))
    curves = ablation.budget_curves(per_seed["budget"], gaps)
    rnd = ablation.summarise({"r": list(per_seed["budget"].get("random", {}).get("lp_N", {}).values())}).get("r")
    ref = (rnd["mean"], rnd["std"], f"random init (n={rnd['n']})") if rnd and rnd["n"] else None
    plot_budget(curves, RESULTS / "budget_curve.png", f"embedded ablation ({SETTING}): pretraining budget", ref)
    budget = {"curves": {r: {str(n): v for n, v in c.items()} for r, c in curves.items()},
              "chosen": ablation.chosen_budget(curves["a"]) if "a" in curves else None}
    lines = ["| row | steps | LP_N | L_vfm gap (nats) |", "|---|---|---|---|"]
    for r, c in curves.items():
        for n, v in c.items():
            gap = f"{v['gap']['mean']:.3f} ± {v['gap']['std']:.3f}" if v["gap"] else ""
            lines.append(f"| {r} | {n} | {v['lp']['mean']:.2f} ± {v['lp']['std']:.2f} (n={v['lp']['n']}) | {gap} |")
    md.append("### budget curve\n\n" + "\n".join(lines) + f"\n\nChosen budget: {budget['chosen']} steps.\n")
    print(md[-1])

# %%
cpu = sum(json.loads(p.read_text())["cpu_s"] for p in RESULTS.glob("*/*.json"))
wall = sum(json.loads(p.read_text())["wall_s"] for p in RESULTS.glob("*/*.json"))
out = {"setting": SETTING, "seeds": {t: list(v) for t, v in S["seeds"].items()}, "tables": summary,
       "sweep": {t: {str(w): v for w, v in p.items()} for t, p in sweep.items()}, "budget": budget,
       "cpu_s_all_runs": cpu, "wall_s_all_runs": wall}  # no sitting time: the file changes only with the results
RESULTS.mkdir(parents=True, exist_ok=True)
(RESULTS / "ablation.json").write_text(json.dumps(out, indent=1))
(RESULTS / "ablation.md").write_text("\n".join(md))
print(f"all runs: {cpu / 3600:.2f} CPU-hours, {wall / 3600:.2f} h wall; this sitting {time.perf_counter() - t0:.0f} s; "
      f"tables {RESULTS / 'ablation.md'}")
if busy:  # not lost: the sitting that holds them writes their results; a later sitting's tables have them
    print(f"skipped, held by another sitting ({len(busy)}): " + ", ".join(f"{t}/{r}/seed {s}" for t, r, s in busy))
