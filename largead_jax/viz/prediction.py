"""The qualitative figure: a validation scan in BEV coloured by prediction, errors in red."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..data.synthetic.classes import PALETTE
from .draw import bev, draw_boxes, id_colours, save_png

ERROR = (255, 0, 0)


def prediction_colours(pred, labels, palette=PALETTE, ignore_index: int = 0) -> np.ndarray:
    """Palette colour of the prediction; red where it disagrees with a (non-ignored) label;
    grey for ignored points."""
    col = np.asarray(palette)[np.clip(pred, 0, len(palette) - 1)].astype(np.uint8)
    wrong = (pred != labels) & (labels != ignore_index)
    col[wrong] = ERROR
    col[labels == ignore_index] = (90, 90, 90)
    return col


def prediction_bev(frame, pred, path, palette=PALETTE) -> Path:
    if frame.labels is None:
        raise ValueError(f"frame {frame.sequence}/{frame.index}: the prediction picture needs labels")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_png(path, bev(frame.points, prediction_colours(pred, frame.labels, palette)))
    return path


def instance_bev(frame, instances, path) -> Path:
    """BEV of a scan coloured by instance id (one colour per instance, stuff / none grey)."""
    col = id_colours(np.where(np.asarray(instances) > 0, instances, -1), none_colour=(90, 90, 90))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_png(path, bev(frame.points, col))
    return path


GT_BLUE, PRED_RED = (70, 130, 255), (255, 60, 60)


def detection_bev(frame, boxes, path, scores=None, min_score: float = 0.0) -> Path:
    """BEV of a scan (grey points) with its ground-truth boxes in blue and `boxes` (a detector's,
    data.frame.Boxes) in red, those scoring at least `min_score` where `scores` are given (the
    decoder keeps up to 100 peaks per class group: all of them bury the picture)."""
    if frame.boxes is None:
        raise ValueError(f"frame {frame.sequence}/{frame.index}: the detection picture needs ground-truth boxes")
    if scores is not None:
        boxes = boxes.select(np.asarray(scores) >= min_score)
    img = bev(frame.points, np.full((frame.num_points, 3), 150, np.uint8))
    img = draw_boxes(draw_boxes(img, frame.boxes, GT_BLUE), boxes, PRED_RED)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_png(path, img)
    return path
