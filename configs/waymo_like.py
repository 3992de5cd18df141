"""Single-source pretraining on the embedded `waymo_like` profile.

    python -m largead_jax.main --config configs/waymo_like.py[:smoke] --workdir DIR
"""
from largead_jax.config_defaults import single_source_config


def get_config(arg=None):
    return single_source_config("waymo_like", arg)
