"""The pictures each job leaves in WORKDIR/pictures: a frame of each source with its
superpixels and temporal pair, the loss curves, the val scan coloured by each model's
prediction (segmentation, zero-shot), instance (panoptic) or boxes (detection)."""
from __future__ import annotations

from pathlib import Path

from ..data.sources import class_info
from ..downstream.robustness import source_info
from ..prepared.cache import PreparedSource
from ..train.metric_log import read_metrics
from .corruption_panel import corruption_panel
from .curves import loss_curves
from .draw import class_palette
from .frame_pictures import frame_pictures, temporal_pair_picture
from .prediction import detection_bev, instance_bev, prediction_bev


def data_pictures(config, root, out_dir) -> None:
    """The first train frame of each source with its superpixels and superpoints, and its
    temporal pair in BEV coloured by segment."""
    kind = config.data.superpixel_kinds[0]
    for src_cfg in config.data.sources.values():
        src = PreparedSource(root, "train", src_cfg.name)
        maps, classes = src.superpixels(0, kind)
        frame_pictures(src[0], maps, out_dir, classes,
                       palette=class_palette(len(class_info(src_cfg.name, src_cfg.options)[0])))
        temporal_pair_picture(src, 0, out_dir)


def corruption_picture(t, out_dir) -> Path:
    """OUT_DIR/corruptions.png: the first val scan of the target `t` under every corruption (the
    robustness job)."""
    return corruption_panel(t.val[0], Path(out_dir) / "corruptions.png", info=source_info(t),
                            palette=class_palette(len(t.class_names)))


def loss_curve_picture(workdir):
    """DIR/pictures/loss_curves.png from DIR/metrics.jsonl (None when nothing was logged)."""
    records = read_metrics(Path(workdir) / "metrics.jsonl")
    if not records:
        return None
    return loss_curves(records, Path(workdir) / "pictures" / "loss_curves.png", f"pretraining, {Path(workdir).name}")


def prediction_pictures(t, first_scan: dict, out_dir, prefix: str = "prediction") -> None:
    """The first val scan of the target `t` in BEV coloured by each model's prediction, errors in
    red (OUT_DIR/<prefix>_<model>.png)."""
    f, palette = t.val[0], class_palette(len(t.class_names))
    for name, pred in first_scan.items():
        prediction_bev(f, pred, Path(out_dir) / f"{prefix}_{name}.png", palette)


def instance_pictures(t, first_scan: dict, out_dir) -> None:
    """The first val scan of the target `t` in BEV coloured by each model's predicted instance
    (stuff grey)."""
    f = t.val[0]
    for name, (_, inst) in first_scan.items():
        instance_bev(f, inst, Path(out_dir) / f"panoptic_{name}.png")


PICTURE_SCORE = 0.3  # the detection pictures draw predictions scoring at least this


def detection_pictures(t, first_scan: dict, out_dir) -> None:
    """The first val scan of the target `t` in BEV with its ground-truth boxes (blue) and each
    model's scoring at least PICTURE_SCORE (red), as the paper's qualitative figure."""
    f = t.val[0]
    for name, (boxes, scores) in first_scan.items():
        detection_bev(f, boxes, Path(out_dir) / f"detection_{name}.png", scores, PICTURE_SCORE)
