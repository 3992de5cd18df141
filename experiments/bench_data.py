"""Data-side timings on one core.

embedded: frame generation (LiDAR + all cameras at the default resolution; target < 1 s per
frame), SLIC, the simulated VFM, projection, the cache, and the temporal segments of one frame
pair (RANSAC + HDBSCAN on voxel centres vs on every point).

real-sized: prepare's stages on frames the size of the real datasets' (embedded scenes scaled
up: nuScenes 6 x 1600 x 900 and ~35k points, SemanticKITTI 1 x 1242 x 375 and ~120k, Waymo
3 x 1920 x 1280 + 2 x 1920 x 886 and ~170k): SLIC at full resolution (the baseline: what prepare
did before data.image_max_pixels) beside SLIC at the default working resolution, the
temporal segments of the frame's pair, the statistics and the writes (the frame stored at full
resolution, as before, beside its working-resolution copy); the projected CPU-hours
for each dataset and the wall hours on one 16-core host (prepare's workers use every core).
Target: a nuScenes-sized key frame in <= 2 s at the working resolution.

    python experiments/bench_data.py [--frames 4] [--section embedded|real|all]

Last line: one JSON object.
"""
import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"  # the target is per core

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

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


# (profile, cameras (W, H), points, frames in the dataset): key frames of nuScenes trainval,
# scans of SemanticKITTI's sequences 00-21, frames of Waymo v2's training + validation
REAL = {"nuscenes": ("nuscenes_like", [(1600, 900)] * 6, 35_000, 34_149),
        "semantickitti": ("kitti_like", [(1242, 375)], 120_000, 43_552),
        "waymo": ("waymo_like", [(1920, 1280)] * 3 + [(1920, 886)] * 2, 170_000, 198_068)}


def _scaled(frame, sizes, points, rng):
    """The frame with its cameras' images resized to `sizes` (a little noise for texture) and its
    points tiled with 3 cm jitter to `points` (what the stages' cost depends on)."""
    import cv2

    from largead_jax.data.frame import Camera, Frame

    cams = []
    for c, (w, h) in zip(frame.cameras, sizes):
        img = cv2.resize(c.image, (w, h), interpolation=cv2.INTER_CUBIC).astype(np.float32)
        img = np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
        K = c.K * np.array([[w / c.hw[1]], [h / c.hw[0]], [1.0]])
        cams.append(Camera(c.name, img, K, c.T_cam_lidar))
    reps = -(-points // frame.num_points)
    pts = np.concatenate([frame.points + rng.normal(0, 0.03, frame.points.shape) for _ in range(reps)])[:points]
    feats = np.tile(frame.features, (reps, 1))[:points]
    lab = None if frame.labels is None else np.tile(frame.labels, reps)[:points]
    ins = None if frame.instances is None else np.tile(frame.instances, reps)[:points]
    return Frame(pts.astype(np.float32), feats, cams, frame.pose, frame.timestamp, frame.source, lab, ins,
                 frame.sequence, frame.index, frame.feature_names)


def real_sized(result, max_pixels=None):
    import tempfile

    from largead_jax.defaults import base_config
    from largead_jax.prepared.items import prepare_item, stored_frame, superpixel_settings
    from largead_jax.prepared.temporal import temporal_params
    from largead_jax.superpixels.kinds import superpixel_maps, working_hw

    c = base_config()
    if max_pixels is not None:
        c.data.image_max_pixels = max_pixels
    settings, params = superpixel_settings(c.data), temporal_params(c.data)
    full = {**settings, "max_pixels": 0}
    print(f"\nreal-sized frames, one core (working resolution: {settings['max_pixels']} pixels)")
    print(f"{'dataset':<14}{'points':>8}{'cams':>5}{'slic full s':>12}{'slic work s':>12}{'work hw':>11}"
          f"{'pair s':>8}{'write full s':>13}{'write work s':>13}{'frame s (full)':>15}{'frame s (work)':>15}{'CPU-h (work)':>13}"
          f"{'16 cores h':>11}")
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        for name, (prof, sizes, npts, nframes) in REAL.items():
            src = load_source(f"synthetic:{prof}", num_scenes=1, frames_per_scene=2)
            f0, f1 = (_scaled(src[i], sizes, npts, rng) for i in (0, 1))
            (sp_full, _), t_full = _time(lambda r: superpixel_maps(f0, "slic", full), 1)
            (sp_work, _), t_work = _time(lambda r: superpixel_maps(f0, "slic", settings), 2)
            _, t_pair = _time(lambda r: temporal_segments([f0, f1], params, seed=0), 1)
            secs = {}
            _, t_io = _time(lambda r: prepare_item(Path(tmp) / f"{name}{r}", stored_frame(f0, settings["max_pixels"]),
                                                   {"slic": (sp_work, None)}, seconds=secs), 2)
            _, t_io_full = _time(lambda r: prepare_item(Path(tmp) / f"{name}f{r}", f0, {"slic": (sp_full, None)},
                                                        seconds=secs), 1)
            frame_full, frame_work = t_full + t_pair + t_io_full, t_work + t_pair + t_io
            cpu_h = frame_work * nframes / 3600
            hw = working_hw(f0.cameras[0].hw, settings["max_pixels"])
            print(f"{name:<14}{f0.num_points:>8}{len(f0.cameras):>5}{t_full:>12.2f}{t_work:>12.2f}"
                  f"{f'{hw[0]}x{hw[1]}':>11}{t_pair:>8.2f}{t_io_full:>13.2f}{t_io:>13.2f}{frame_full:>15.2f}{frame_work:>15.2f}"
                  f"{cpu_h:>13.1f}{cpu_h / 16:>11.2f}")
            result[f"real_{name}"] = dict(points=f0.num_points, cameras=len(f0.cameras), slic_full_s=t_full,
                                          slic_working_s=t_work, working_hw=list(hw), temporal_pair_s=t_pair,
                                          statistics_write_full_s=t_io_full, statistics_write_working_s=t_io,
                                          frame_full_s=frame_full, frame_working_s=frame_work,
                                          frames=nframes, cpu_hours=cpu_h, wall_hours_16_cores=cpu_h / 16,
                                          speedup=frame_full / frame_work)
    nu = result["real_nuscenes"]
    print(f"nuScenes-sized key frame at the working resolution: {nu['frame_working_s']:.2f} s (target <= 2 s: "
          f"{'met' if nu['frame_working_s'] <= 2 else 'NOT met'}); {nu['speedup']:.1f}x faster than full resolution")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--section", choices=("embedded", "real", "all"), default="all")
    p.add_argument("--max-pixels", type=int, default=None, help="data.image_max_pixels (default: the config's)")
    a = p.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    result = {}
    if a.section in ("real", "all"):
        real_sized(result, a.max_pixels)
    if a.section == "real":
        print(json.dumps(result))
        return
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
