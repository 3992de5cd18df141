"""Zero-shot segmentation on the embedded nuScenes-like scenes (OpenScene's 3D distillation):
the simulated language-aligned teacher (a stand-in for CLIP, labelled so in eval.json) is
distilled into the backbone from a LargeAD checkpoint and from random init, and each is scored
by text prompts alone (mIoU, mAcc).

    python -m largead_jax.main --config configs/zeroshot.py[:smoke] --workdir DIR \
        --config.downstream.checkpoint=PRETRAIN_DIR/checkpoints
Leaving the checkpoint empty pretrains in DIR first (resuming); "random" distils only into the
random-initialised backbone. With real CLIP weights and data (nothing is downloaded):
    --config.zeroshot.teacher=clip --config.zeroshot.clip_weights=/models/ViT-B-16.pt
    (OpenAI's TorchScript file as downloaded, read without torch and without running it; for
    open_clip's LAION weights, e.g. open_clip_model.safetensors, add --config.zeroshot.clip_activation=gelu)
or the variant `configs/zeroshot.py:clip=/models/ViT-B-16.pt,nuscenes=/data/nuscenes` (nuScenes
v1.0-trainval with its split file at <root>/splits.json, 16 lidarseg classes in the prompts).
"""
from largead_jax.defaults import dataset_source, embedded_config, parse_arg


def get_config(arg=None):
    a = parse_arg(arg, smoke=False, clip="", nuscenes="")
    c = embedded_config(("nuscenes_like",), a.smoke)
    c.job = "zeroshot"
    if a.clip:
        c.zeroshot.update(teacher="clip", clip_weights=a.clip)
    if a.nuscenes:
        c.data.sources = {"nusc": dataset_source("nuscenes", a.nuscenes, version="v1.0-trainval",
                                                 split_file=f"{a.nuscenes}/splits.json")}
        c.probe.source = "nusc"
        # distillation reads no superpixel: SLIC alone is prepared (VFM masks would need vfm_dir);
        # pass the LargeAD checkpoint with --config.downstream.checkpoint (pretraining on real data
        # has its own config, README "Real datasets")
        c.data.superpixel_kinds = ("slic",)
        c.pretrain.superpixel_kind = "slic"
        c.loss.cdp.enabled = False
    # distillation: every train scan with camera-seen points is a target; more steps than the
    # few-shot fine-tuning, as no label is read
    c.finetune.update(steps=12 if a.smoke else 300)
    return c
