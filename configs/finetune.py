"""Few-shot fine-tuning on the embedded nuScenes-like scenes: the whole MinkUNet + head with
cross-entropy + Lovasz-Softmax, beside a random-initialised backbone trained the same way.

    python -m largead_jax.main --config configs/finetune.py --workdir DIR \
        --config.downstream.checkpoint=PRETRAIN_DIR/checkpoints --config.downstream.label_fraction=1
Leaving the checkpoint empty pretrains in DIR first (resuming); "random" trains only the
random-initialised backbone.
"""
from largead_jax.config_defaults import single_source_config


def get_config(arg=None):
    c = single_source_config("nuscenes_like", arg)
    c.job = "finetune"
    return c
