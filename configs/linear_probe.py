"""Linear probing on the embedded nuScenes-like scenes (frozen backbone and batch norm, a 1x1
classifier), beside a random-initialised backbone probed the same way.

    python -m largead_jax.main --config configs/linear_probe.py --workdir DIR \
        --config.downstream.checkpoint=PRETRAIN_DIR/checkpoints     # or "random"
Leaving the checkpoint empty pretrains in DIR first (resuming). Label fraction:
--config.downstream.label_fraction=1|5|10|25|100.
"""
from largead_jax.defaults import embedded_config, parse_arg


def get_config(arg=None):
    a = parse_arg(arg, smoke=False)
    c = embedded_config(("nuscenes_like",), a.smoke)
    c.job = "linear_probe"
    return c
