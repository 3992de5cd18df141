"""Multi-source pretraining on the three embedded sensor profiles (the main job's default).

    python -m largead_jax.main --config configs/multisource.py --workdir DIR
    python -m largead_jax.main --config configs/multisource.py:smoke --workdir DIR
"""
from largead_jax.config_defaults import base_config, synthetic_source


def get_config(arg=None):
    smoke = arg == "smoke"
    if arg not in (None, "", "smoke"):
        raise ValueError(f"unknown config variant {arg!r} (use ':smoke' or nothing)")
    c = base_config()
    scenes, val, frames = (1, 1, 4) if smoke else (6, 2, 8)
    c.data.sources = dict(
        nuscenes_like=synthetic_source("nuscenes_like", scenes, val, frames, share=1 / 3),
        kitti_like=synthetic_source("kitti_like", scenes, val, frames, share=1 / 3),
        waymo_like=synthetic_source("waymo_like", scenes, val, frames, share=1 / 3),
    )
    if smoke:  # a few seconds of each stage
        c.model.update(arch="minkunet18", width=0.25, buckets=(32768,))
        c.pretrain.update(steps=6, batch_size=2, image_hw=(96, 160), cameras_per_scan=1, log_every=2,
                          checkpoint_every=3, max_points_per_scan=20000)
    else:
        c.model.update(arch="minkunet34", width=0.5, buckets=(32768, 65536))
        c.pretrain.update(max_points_per_scan=30000)  # nuScenes-sized scans keep a CPU step ~1-2 s
    return c
