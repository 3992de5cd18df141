"""Panoptic segmentation on the embedded nuScenes-like scenes: the backbone fine-tuned with a
semantic head and a centre-offset branch, from the checkpoint and from random init, at each of
panoptic.fractions of the train scans; PQ, PQ-dagger, RQ, SQ and mIoU on the val scans.

    python -m largead_jax.main --config configs/panoptic.py[:smoke] --workdir DIR \
        --config.downstream.checkpoint=PRETRAIN_DIR/checkpoints
The embedded train split has 48 scans: 5% and 20% of them (every 20th / 5th scan) leave 3 and
10 labelled scans, the handful that the paper's 1% and 5% of Panoptic-nuScenes leave per scene.
Leaving the checkpoint empty pretrains in DIR first (resuming).
"""
from largead_jax.defaults import embedded_config, parse_arg


def get_config(arg=None):
    a = parse_arg(arg, smoke=False)
    c = embedded_config(("nuscenes_like",), a.smoke)
    c.job = "panoptic"
    c.downstream.fraction_mode = "scans"
    c.panoptic.fractions = (25.0, 50.0) if a.smoke else (5.0, 20.0)
    if a.smoke:
        c.panoptic.min_points = 10   # else the source's protocol (downstream/panoptic.min_points_rule)
    return c
