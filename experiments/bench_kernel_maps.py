"""Host kernel-map building (the loader thread's work per batch): this checkout against the kernel
maps of an earlier commit, side by side in one run, on the same batches.

    python experiments/bench_kernel_maps.py [--against 0208105] [--reps 7]

Batches, from embedded nuScenes-like scans (~30k points each):
- detection: two whole scans on the VoxelNet grid of configs/detection.py (0.1 x 0.1 x 0.2 m,
  +-51.2 m; the fine-tuning loader's `build_grid_batch`: four strided maps, four 3x3x3 maps);
- pretraining: two whole scans on the MinkUNet's cylindrical grid (`build_batch`, five levels).
`--against` names a commit whose largead_jax/sparse/kernel_map.py is loaded from git and used
for the baseline column (the rest of the batch code is this checkout's); 0208105 is the last
commit before the separable conv rule, offset-major queries and the skipped identity sort.
Every batch is built by both and compared array by array: the timings are only reported for
equal batches. Rounds alternate the two, medians over --reps. The work is numpy on one thread.
Last line: one JSON object.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import time
import types
from pathlib import Path

import jax
import numpy as np

from largead_jax.data import load_source
from largead_jax.sparse import batch as batch_mod
from largead_jax.sparse import grid_batch

ROOT = Path(__file__).resolve().parents[1]
DETECTION = dict(point_range=(-51.2, -51.2, -5.0, 51.2, 51.2, 3.0), voxel_size=(0.1, 0.1, 0.2),
                 buckets=(32768, 65536, 98304))            # configs/detection.py
# the names batch.py and grid_batch.py take from kernel_map
USED = {batch_mod: ("submanifold_pairs", "blocks_from_pairs", "downsample", "neighbour_table"),
        grid_batch: ("conv_pairs",)}


def module_at(rev: str) -> types.ModuleType:
    """largead_jax/sparse/kernel_map.py as of `rev`, importable next to this checkout's package."""
    try:
        src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:largead_jax/sparse/kernel_map.py"],
                             capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        raise SystemExit(f"--against {rev}: cannot read largead_jax/sparse/kernel_map.py there "
                         f"({getattr(e, 'stderr', '') or e})")
    name = f"largead_jax.sparse._kernel_map_at_{rev}"
    mod = types.ModuleType(name)
    mod.__package__ = "largead_jax.sparse"
    sys.modules[name] = mod   # dataclasses look their module up while the class is made
    exec(compile(src, f"{rev}:largead_jax/sparse/kernel_map.py", "exec"), mod.__dict__)
    return mod


@contextlib.contextmanager
def maps_from(mod):
    saved = {(m, n): getattr(m, n) for m, names in USED.items() for n in names}
    try:
        for m, names in USED.items():
            for n in names:
                setattr(m, n, getattr(mod, n))
        yield
    finally:
        for (m, n), f in saved.items():
            setattr(m, n, f)


def host_arrays(sb) -> list:
    """Every array a batch carries to the step, and its counts."""
    return (jax.tree_util.tree_leaves(sb.arrays()) + [np.asarray(c) for c in sb.coords]
            + [np.asarray(sb.num_voxels), np.asarray([k.pairs for k in sb.sub + sb.down]),
               np.asarray(sb.capacity.voxels)])


def equal(a, b) -> bool:
    la, lb = host_arrays(a), host_arrays(b)
    return len(la) == len(lb) and all(x.dtype == y.dtype and np.array_equal(x, y) for x, y in zip(la, lb))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--against", default="0208105")
    p.add_argument("--reps", type=int, default=7)
    a = p.parse_args()
    base = module_at(a.against)
    src = load_source("synthetic:nuscenes_like", num_scenes=1, frames_per_scene=4, seed=3)
    scans = [src[i].points for i in range(4)]
    cases = {"detection": lambda pts: grid_batch.build_grid_batch(pts, **DETECTION),
             "pretraining": lambda pts: batch_mod.build_batch(pts, buckets=(32768, 65536, 98304))}
    res = {"against": a.against, "points_per_scan": [len(s) for s in scans], "cpu": os.cpu_count(), "cases": {}}
    print(f"host kernel maps per batch of two scans ({np.mean(res['points_per_scan']):.0f} points each), "
          f"medians of {a.reps}: kernel_map.py at {a.against} | this checkout")
    for name, build in cases.items():
        batches = [scans[:2], scans[2:]]
        for pts in batches:  # equal first: a faster map that differs is no result
            with maps_from(base):
                ref = build(pts)
            if not equal(ref, build(pts)):
                raise SystemExit(f"{name}: the batch differs from the one kernel_map.py at {a.against} builds")
        t = {"baseline": [], "this": []}
        for r in range(a.reps + 1):   # the first round warms both up
            for side in ("baseline", "this") if r % 2 else ("this", "baseline"):
                with maps_from(base) if side == "baseline" else contextlib.nullcontext():
                    t0 = time.perf_counter()
                    build(batches[r % 2])
                    if r:
                        t[side].append(1e3 * (time.perf_counter() - t0))
        ms = {k: float(np.median(v)) for k, v in t.items()}
        sb = build(batches[0])
        res["cases"][name] = dict(ms, speedup=ms["baseline"] / ms["this"], voxels=[int(v) for v in sb.num_voxels],
                                  pairs=int(sum(k.pairs for k in sb.sub + sb.down)))
        print(f"  {name:12s} {ms['baseline']:7.0f} ms | {ms['this']:7.0f} ms   ({ms['baseline'] / ms['this']:.2f}x; "
              f"voxels per level {res['cases'][name]['voxels']}, batches equal)")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
