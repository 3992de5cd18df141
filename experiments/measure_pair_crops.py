"""How much of a temporal pair's shared segments a spatial crop can keep (issue: pairs after the loader).

For the pairs the ablation's loader draws (row (b), source N, steps 0..S-1), the fraction of the
temporal segments the prepared pair shares that are still in both frames after the crop
(`pairs/shared_fraction` in metrics.jsonl), for:
- the loader's crop: `cap` points nearest (ground plane) to one world-frame centre, drawn among
  the points the chosen camera sees;
- the best centre for that pair: the same crop at the loader's centre and at `--candidates` other
  camera-visible points, the best one kept (what a rule placing the centre well could reach);
- larger caps with the loader's centre, and the share of the scan's points each cap keeps;
- the loader's other crop, `crop="random"`: each frame thinned to `cap` points drawn at random
  (no region: both frames keep the whole place, sparser).

    python experiments/measure_pair_crops.py --scratch /tmp/largead_ablation_full [--steps 16]

Needs the ablation's prepared data (SCRATCH/data, written by experiments/ablation.py). Prints a
table and writes its numbers to --out (JSON) when given.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from largead_jax.common.cli import config_from_file
from largead_jax.data.projection import project_points
from largead_jax.train.augment import crop_indices
from largead_jax.train.loader import PretrainLoader

HERE = Path(__file__).parent


def _ablation_config(row: str, seed: int):
    return config_from_file(f"configs/ablation.py:setting=full,table=ablation,row={row},seed={seed}", HERE.parent)


def _local(frame, centre):
    pose = np.asarray(frame.pose, np.float64)
    return (pose[:3, :3].T @ (centre - pose[:3, 3]))[:2]


def _world(frame, idx):
    pose = np.asarray(frame.pose, np.float64)
    return pose[:3, :3] @ frame.points[idx, :3].astype(np.float64) + pose[:3, 3]


def kept_fraction(frames, ids, centre, cap, rng=None) -> float:
    """Shared segments of the pair left in both frames after cropping each frame to `cap` points
    around the world point `centre` (None: thinned at random with `rng`), over those of the
    prepared pair (nan if it shares none)."""
    ids = [np.asarray(i) for i in ids]
    shared = np.intersect1d(ids[0][ids[0] >= 0], ids[1][ids[1] >= 0])
    if not len(shared):
        return float("nan")
    kept = []
    for f, i in zip(frames, ids):
        if centre is None:
            keep = crop_indices(f.points, cap, rng, "random")
        else:
            keep = crop_indices(f.points, cap, None, "spatial", centre=_local(f, centre))
        k = i if keep is None else i[keep]
        kept.append(k[k >= 0])
    return len(np.intersect1d(np.intersect1d(kept[0], kept[1]), shared)) / len(shared)


def measure(loader, steps: int, caps, candidates: int, seed: int) -> list[dict]:
    entry = next(s for s in loader.sources if s.key == "N")
    rows = []
    for step in range(steps):
        _, (ids, pids), frames, cams, centre = loader.draw(step, entry, 0)  # N's first pair, as the loader draws it
        f0 = frames[0]
        seen = np.unique(np.concatenate([project_points(f0.points, c.K, c.T_cam_lidar, c.hw)[0]
                                         for c in map(f0.camera, cams)]))
        cand = np.random.default_rng([seed, step]).choice(seen, size=min(candidates, len(seen)), replace=False)
        row = {"step": step, "points": [int(f.num_points) for f in frames],
               "prepared_shared": int(len(np.intersect1d(np.asarray(ids)[np.asarray(ids) >= 0],
                                                         np.asarray(pids)[np.asarray(pids) >= 0])))}
        for cap in caps:
            row[f"loader_{cap}"] = kept_fraction(frames, [ids, pids], centre, cap)
            row[f"best_{cap}"] = max([row[f"loader_{cap}"]] + [kept_fraction(frames, [ids, pids], _world(f0, i), cap)
                                                              for i in cand])
            row[f"thinned_{cap}"] = kept_fraction(frames, [ids, pids], None, cap,
                                                  np.random.default_rng([seed, step, cap]))
            row[f"points_{cap}"] = float(np.mean([min(1.0, cap / f.num_points) for f in frames]))
        rows.append(row)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scratch", default="/tmp/largead_ablation_full")
    ap.add_argument("--steps", type=int, default=16)
    ap.add_argument("--caps", default="12000,20000,30000")
    ap.add_argument("--candidates", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="")
    a = ap.parse_args(argv)
    caps = [int(c) for c in a.caps.split(",")]
    config = _ablation_config("b", a.seed)
    loader = PretrainLoader(config, Path(a.scratch) / "data")
    rows = measure(loader, a.steps, caps, a.candidates, a.seed)

    def mean(key):
        v = [r[key] for r in rows if np.isfinite(r[key])]
        return float(np.mean(v)) if v else float("nan")

    print(f"{len(rows)} pairs of source N (row b, seed {a.seed}); scans of {mean_pts(rows):.0f} points; "
          f"prepared pairs share {np.mean([r['prepared_shared'] for r in rows]):.1f} segments")
    print("| cap (points) | share of the scan's points | shared fraction, loader's centre | best of "
          f"{a.candidates} camera-visible centres | thinned at random |")
    print("|---|---|---|---|---|")
    summary = {}
    for cap in caps:
        summary[cap] = {k: mean(f"{k}_{cap}") for k in ("points", "loader", "best", "thinned")}
        s = summary[cap]
        print(f"| {cap} | {s['points']:.2f} | {s['loader']:.3f} | {s['best']:.3f} | {s['thinned']:.3f} |")
    if a.out:
        Path(a.out).write_text(json.dumps({"rows": rows, "summary": {str(k): v for k, v in summary.items()}}, indent=1))


def mean_pts(rows):
    return float(np.mean([p for r in rows for p in r["points"]]))


if __name__ == "__main__":
    main()
