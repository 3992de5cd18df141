"""Single-source pretraining on the embedded `waymo_like` profile (L_cdp has no second source).

    python -m largead_jax.main --config configs/waymo_like.py[:smoke] --workdir DIR
"""
from largead_jax.defaults import embedded_config, parse_arg


def get_config(arg=None):
    a = parse_arg(arg, smoke=False)
    return embedded_config(("waymo_like",), a.smoke)
