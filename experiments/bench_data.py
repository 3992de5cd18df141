"""Data-side timings on one core: frame generation (LiDAR + all cameras at the default
resolution; target < 1 s per frame), SLIC, the simulated VFM, projection, the cache, and the
temporal segments of one frame pair (RANSAC + HDBSCAN on voxel centres vs on every point).

    python experiments/bench_data.py [--frames 4]

Last line: one JSON object.
"""
import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"  # the target is per core

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from largead_jax.data import load_source  # noqa: E402
from largead_jax.data.projection import project_frame  # noqa: E402
from largead_jax.prepared import cache  # noqa: E402
from largead_jax.prepared.temporal_segments import SegmentParams, purity_coverage, temporal_segments  # noqa: E402
from largead_jax.superpixels.simulated_vfm import simulated_vfm  # noqa: E402
from largead_jax.superpixels.slic import slic_superpixels  # noqa: E402


def _time(fn, reps):
    out, ts = None, []
    for r in range(reps):
        t = time.perf_counter()
        out = fn(r)
        ts.append(time.perf_counter() - t)
    return out, float(np.median(ts))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--frames", type=int, default=4)
    a = p.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    result = {}
    print(f"{'profile':<14}{'points':>8}{'cams':>5}{'frame s':>9}{'lidar-only s':>13}{'slic s':>8}{'vfm s':>7}"
          f"{'proj s':>8}{'write s':>8}{'read s':>7}{'pair s':>8}{'pair s (all pts)':>17}{'purity':>7}{'cover':>6}")
    for prof in ("nuscenes_like", "kitti_like", "waymo_like"):
        src = load_source(f"synthetic:{prof}", num_scenes=1, frames_per_scene=a.frames + 1)
        lid = load_source(f"synthetic:{prof}", num_scenes=1, frames_per_scene=a.frames + 1, cameras=False)
        src[0], lid[0]  # scene layout built once, outside the timing
        f, t_frame = _time(lambda r: src[r + 1], a.frames)
        _, t_lidar = _time(lambda r: lid[r + 1], a.frames)
        _, t_slic = _time(lambda r: [slic_superpixels(c.image) for c in f.cameras], 2)
        _, t_vfm = _time(lambda r: [simulated_vfm(c, "sam") for c in f.cameras], 2)
        _, t_proj = _time(lambda r: project_frame(f), 3)
        blob, t_write = _time(lambda r: cache.frame_to_bytes(f), 2)
        _, t_read = _time(lambda r: cache.frame_from_bytes(blob), 3)
        pair = [lid[1], lid[2]]
        ids, t_pair = _time(lambda r: temporal_segments(pair, SegmentParams()), 2)
        _, t_pair_all = _time(lambda r: temporal_segments(pair, SegmentParams(voxel=0.0)), 1)
        pur, cov = purity_coverage(np.concatenate(ids), np.concatenate([p.instances for p in pair]))
        print(f"{prof:<14}{f.num_points:>8}{len(f.cameras):>5}{t_frame:>9.3f}{t_lidar:>13.3f}{t_slic:>8.3f}"
              f"{t_vfm:>7.3f}{t_proj:>8.3f}{t_write:>8.3f}{t_read:>7.3f}{t_pair:>8.3f}{t_pair_all:>17.3f}"
              f"{pur:>7.3f}{cov:>6.3f}")
        result[prof] = dict(points=f.num_points, cameras=len(f.cameras), frame_s=t_frame, lidar_only_s=t_lidar,
                            slic_s=t_slic, vfm_s=t_vfm, projection_s=t_proj, cache_write_s=t_write,
                            cache_read_s=t_read, frame_under_1s=t_frame < 1.0, temporal_pair_s=t_pair,
                            temporal_pair_all_points_s=t_pair_all, temporal_purity=pur, temporal_coverage=cov)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
