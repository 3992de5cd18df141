"""The detection table of docs/results/detection.md from the eval.json of detection runs that differ only in their
seed: per model and label fraction the mean ± sd of mAP and NDS (in %) over the seeds, and the
pretrained row's paired difference to random init with its 95% interval.

    python experiments/detection_table.py DET_0 DET_1 DET_2
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from largead_jax.ablation import format_table, table_cells


def per_seed(dirs) -> tuple[dict, list]:
    """model -> "mAP @ f%" / "NDS @ f%" -> {seed: value in %}, and the columns in fraction order."""
    rows, columns = {}, []
    for seed, d in enumerate(dirs):
        path = Path(d) / "eval.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no detection result (run the detection job with --workdir {d})")
        for key, r in json.loads(path.read_text())["models"].items():
            model, _, frac = key.partition("@")
            for metric in ("mAP", "NDS"):
                col = f"{metric} @ {frac}"
                if col not in columns:
                    columns.append(col)
                rows.setdefault(model, {}).setdefault(col, {})[seed] = 100.0 * float(r[metric])
    return rows, columns


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", help="workdirs of the detection job, one per seed")
    a = ap.parse_args(argv)
    rows, columns = per_seed(a.dirs)
    ref = "random_init" if "random_init" in rows else None
    print(format_table(table_cells(rows, ref), columns, {"random_init": "random init"}, "random init" if ref else None))


if __name__ == "__main__":
    main()
