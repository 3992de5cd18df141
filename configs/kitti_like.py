"""Single-source pretraining on the embedded `kitti_like` profile.

    python -m largead_jax.main --config configs/kitti_like.py[:smoke] --workdir DIR
"""
from largead_jax.config_defaults import single_source_config


def get_config(arg=None):
    return single_source_config("kitti_like", arg)
