"""How much of a temporal pair's shared segments a spatial crop can keep (issue: pairs after the loader).

For the pairs the ablation's loader draws (row (b), source N, steps 0..S-1), the fraction of the
temporal segments the prepared pair shares that are still in both frames after the crop
(`pairs/shared_fraction` in metrics.jsonl), for:
- the loader's crop: `cap` points nearest (ground plane) to one world-frame centre, drawn among
  the points the chosen camera sees;
- the best centre for that pair: the same crop at the loader's centre and at `--candidates` other
  camera-visible points, the best one kept (what a rule placing the centre well could reach);
- larger caps with the loader's centre, and the share of the scan's points each cap keeps;
- the loader's other crops: `crop="random"`, each frame thinned to `cap` points drawn at random
  (no region: both frames keep the whole place, sparser); `crop="outer"`, the `cap` points
  farthest from frame t's sensor (world frame) in each frame: the region outside a disk;
- for the loader's crops, the share of the points the chosen camera sees that the crop keeps
  (what L_vfm keeps to pool), both frames averaged.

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


def _keep(frame, centre, cap, rng, mode):
    """Indices frame keeps (None: all) when cropped to `cap` points: around / outside the world
    point `centre` (mode "spatial" / "outer"), or thinned at random with `rng` (centre None)."""
    if centre is None:
        return crop_indices(frame.points, cap, rng, "random")
    return crop_indices(frame.points, cap, None, mode, centre=_local(frame, centre))


def kept_fraction(frames, ids, centre, cap, rng=None, mode="spatial") -> float:
    """Shared segments of the pair left in both frames after cropping each frame to `cap` points
    (_keep), over those of the prepared pair (nan if it shares none)."""
    ids = [np.asarray(i) for i in ids]
    shared = np.intersect1d(ids[0][ids[0] >= 0], ids[1][ids[1] >= 0])
    if not len(shared):
        return float("nan")
    kept = []
    for f, i in zip(frames, ids):
        keep = _keep(f, centre, cap, rng, mode)
        k = i if keep is None else i[keep]
        kept.append(k[k >= 0])
    return len(np.intersect1d(np.intersect1d(kept[0], kept[1]), shared)) / len(shared)


def visible_kept(frames, seen, centre, cap, rng=None, mode="spatial") -> float:
    """Share of each frame's camera-visible points (`seen`: indices per frame) the crop keeps,
    averaged over the frames."""
    out = []
    for f, v in zip(frames, seen):
        keep = _keep(f, centre, cap, rng, mode)
        out.append(1.0 if keep is None else len(np.intersect1d(keep, v)) / max(len(v), 1))
    return float(np.mean(out))


def measure(loader, steps: int, caps, candidates: int, seed: int) -> list[dict]:
    entry = next(s for s in loader.sources if s.key == "N")
    rows = []
    for step in range(steps):
        _, (ids, pids), frames, cams, centre = loader.draw(step, entry, 0)  # N's first pair, as the loader draws it
        f0 = frames[0]
        seen = [np.unique(np.concatenate([project_points(f.points, c.K, c.T_cam_lidar, c.hw)[0]
                                          for c in map(f.camera, cams)])) for f in frames]
        cand = np.random.default_rng([seed, step]).choice(seen[0], size=min(candidates, len(seen[0])), replace=False)
        sensor = np.asarray(f0.pose, np.float64)[:3, 3]  # the outer crop's centre (the loader's)
        row = {"step": step, "points": [int(f.num_points) for f in frames],
               "prepared_shared": int(len(np.intersect1d(np.asarray(ids)[np.asarray(ids) >= 0],
                                                         np.asarray(pids)[np.asarray(pids) >= 0])))}
        for cap in caps:
            row[f"loader_{cap}"] = kept_fraction(frames, [ids, pids], centre, cap)
            row[f"best_{cap}"] = max([row[f"loader_{cap}"]] + [kept_fraction(frames, [ids, pids], _world(f0, i), cap)
                                                              for i in cand])
            row[f"thinned_{cap}"] = kept_fraction(frames, [ids, pids], None, cap,
                                                  np.random.default_rng([seed, step, cap]))
            row[f"outer_{cap}"] = kept_fraction(frames, [ids, pids], sensor, cap, mode="outer")
            row[f"visible_loader_{cap}"] = visible_kept(frames, seen, centre, cap)
            row[f"visible_thinned_{cap}"] = visible_kept(frames, seen, None, cap, np.random.default_rng([seed, step, cap]))
            row[f"visible_outer_{cap}"] = visible_kept(frames, seen, sensor, cap, mode="outer")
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
    print("shared fraction (camera-visible points kept):")
    print("| cap (points) | share of the scan's points | loader's centre | best of "
          f"{a.candidates} camera-visible centres | thinned at random | outer (outside a disk at the sensor) |")
    print("|---|---|---|---|---|---|")
    keys = ("points", "loader", "best", "thinned", "outer", "visible_loader", "visible_thinned", "visible_outer")
    summary = {}
    for cap in caps:
        summary[cap] = {k: mean(f"{k}_{cap}") for k in keys}
        s = summary[cap]
        print(f"| {cap} | {s['points']:.2f} | {s['loader']:.3f} ({s['visible_loader']:.2f}) | {s['best']:.3f} | "
              f"{s['thinned']:.3f} ({s['visible_thinned']:.2f}) | {s['outer']:.3f} ({s['visible_outer']:.2f}) |")
    if a.out:
        Path(a.out).write_text(json.dumps({"rows": rows, "summary": {str(k): v for k, v in summary.items()}}, indent=1))


def mean_pts(rows):
    return float(np.mean([p for r in rows for p in r["points"]]))


if __name__ == "__main__":
    main()
