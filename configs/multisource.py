"""Multi-source pretraining on the three embedded sensor profiles (the main job's default).

    python -m largead_jax.main --config configs/multisource.py --workdir DIR
    python -m largead_jax.main --config configs/multisource.py:smoke --workdir DIR
"""
from largead_jax.config_defaults import embedded_config

PROFILES = ("nuscenes_like", "kitti_like", "waymo_like")


def get_config(arg=None):
    return embedded_config(PROFILES, arg)
