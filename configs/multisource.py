"""Multi-source pretraining on the three embedded sensor profiles (the main job's default).

    python -m largead_jax.main --config configs/multisource.py --workdir DIR
    python -m largead_jax.main --config configs/multisource.py:smoke --workdir DIR

Every term of Eq. 12 on: L_vfm over SAM-like superpixels, L_tmp / L_p2s on temporal pairs,
L_cdp between the sources that meet in a batch (superpoints pooled per SEEM-like class).
`smoke` (largead_jax.defaults.embedded_config) shrinks every stage to seconds.
"""
from largead_jax.defaults import embedded_config, parse_arg

PROFILES = ("nuscenes_like", "kitti_like", "waymo_like")


def get_config(arg=None):
    a = parse_arg(arg, smoke=False)
    return embedded_config(PROFILES, a.smoke)
