"""Few-shot fine-tuning on the embedded nuScenes-like scenes: the whole MinkUNet + head with
cross-entropy + Lovasz-Softmax, beside a random-initialised backbone trained the same way.

    python -m largead_jax.main --config configs/finetune.py --workdir DIR \
        --config.downstream.checkpoint=PRETRAIN_DIR/checkpoints --config.downstream.label_fraction=1
Leaving the checkpoint empty pretrains in DIR first (resuming); "random" trains only the
random-initialised backbone.
"""
from largead_jax.defaults import embedded_config, parse_arg


def get_config(arg=None):
    a = parse_arg(arg, smoke=False)
    c = embedded_config(("nuscenes_like",), a.smoke)
    c.job = "finetune"
    return c
