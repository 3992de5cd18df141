"""The corrupted benchmark on the embedded nuScenes-like scenes: pretrain (or resume) in DIR,
linear-probe the pretrained and a random-initialised backbone, and score both on the clean val
split and under 8 corruptions x 3 levels (mCE / mRR vs the random-init model).

    python -m largead_jax.main --config configs/robustness.py[:smoke] --workdir DIR
    python -m largead_jax.main --config configs/robustness.py --workdir DIR \
        --config.downstream.checkpoint=OTHER/checkpoints      # an existing pretraining run
"""
from largead_jax.defaults import embedded_config, parse_arg


def get_config(arg=None):
    a = parse_arg(arg, smoke=False)
    c = embedded_config(("nuscenes_like",), a.smoke)
    c.job = "robustness"
    return c
