"""Zero-shot segmentation on the embedded nuScenes-like scenes (OpenScene's 3D distillation):
the simulated language-aligned teacher (a stand-in for CLIP, labelled so in eval.json) is
distilled into the backbone from a LargeAD checkpoint and from random init, and each is scored
by text prompts alone (mIoU, mAcc).

    python -m largead_jax.main --config configs/zeroshot.py[:smoke] --workdir DIR \
        --config.downstream.checkpoint=PRETRAIN_DIR/checkpoints
Leaving the checkpoint empty pretrains in DIR first (resuming); "random" distils only into the
random-initialised backbone. With real CLIP weights and data (nothing is downloaded):
    --config.zeroshot.teacher=clip --config.zeroshot.clip_weights=/models/ViT-B-16.pt
    (OpenAI's file saved as a state dict; for open_clip's LAION .safetensors add
    --config.zeroshot.clip_activation=gelu)
"""
from largead_jax.defaults import embedded_config, parse_arg


def get_config(arg=None):
    a = parse_arg(arg, smoke=False)
    c = embedded_config(("nuscenes_like",), a.smoke)
    c.job = "zeroshot"
    # distillation: every train scan with camera-seen points is a target; more steps than the
    # few-shot fine-tuning, as no label is read
    c.finetune.update(steps=12 if a.smoke else 300)
    return c
