"""What experiments/ablation.py runs and where it keeps it (the rows themselves: configs/ablation.py).

    python experiments/ablation.py --config configs/ablation_run.py:full                 # every table, resumable
    python experiments/ablation.py --config configs/ablation_run.py:full --config.tables=ablation --config.seeds=3
    python experiments/ablation.py --config configs/ablation_run.py:full --config.run=False  # tables from the files
    python experiments/ablation.py --config configs/ablation_run.py:full --config.tables=ablation --config.rows=g,f_nkw

Sittings may run side by side on one results and scratch folder: a run that another sitting holds
is skipped (and counted) rather than run twice; its result enters the tables of a later sitting.

Argument: the setting (smoke: CI's, its numbers mean nothing | full: docs/results/ablation.md's).
"""
from ml_collections import ConfigDict


def get_config(arg: str = "smoke") -> ConfigDict:
    c = ConfigDict()
    c.setting = arg or "smoke"
    c.results = ""   # per-run result files and the tables; "" = docs/ablation/<setting> (full) or a temporary folder
    c.scratch = ""   # prepared data and checkpoints; "" = /tmp/largead_ablation_<setting>
    c.tables = ""    # comma-separated tables to run; "" = all
    c.seeds = ""     # comma-separated seeds to run; "" = each table's (the others' finished runs still enter the tables)
    c.rows = ""      # comma-separated rows to run; "" = each table's (the same: the others' finished runs still count)
    c.run = True     # False: run nothing, build the tables from the result files there are
    return c
