"""Ground-truth sampling (SECOND's database augmentation, OpenPCDet's gt_sampling): the boxes
of the training scans, with the points inside them, form a database; each training scan gets
extra boxes of each class pasted in, at the place they were recorded, until it holds the
class's SAMPLE_GROUPS count (LIMIT_WHOLE_SCENE); a candidate whose bird's-eye-view box touches
a box already there (rotated IoU > 0) is rejected, and the scan's own points inside a pasted
box are removed. Only boxes with at least `min_points` points enter the database (OpenPCDet's
filter_by_min_points 5). Built from the label-fraction's scans only.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..data.frame import Boxes
from .box_nms import bev_corners, rotated_iou

# OpenPCDet's nuScenes SAMPLE_GROUPS; the embedded cyclist as the bicycle
SAMPLE_GROUPS = {"car": 2, "truck": 3, "construction_vehicle": 7, "bus": 4, "trailer": 6, "barrier": 2,
                 "motorcycle": 6, "bicycle": 6, "pedestrian": 2, "traffic_cone": 2, "cyclist": 6}


def points_in_box(points, center, size, yaw) -> np.ndarray:
    """Mask of the points inside one box (size as w, l, h; the length along yaw)."""
    d = np.asarray(points, np.float64)[:, :3] - center
    c, s = np.cos(yaw), np.sin(yaw)
    lx, ly = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
    w, length, h = size
    return (np.abs(lx) <= length / 2) & (np.abs(ly) <= w / 2) & (np.abs(d[:, 2]) <= h / 2)


@dataclasses.dataclass
class Entry:
    name: str
    box: Boxes          # one box
    points: np.ndarray  # (n, 3) in the recorded scan's LiDAR frame
    features: np.ndarray


def build_database(frames, names, detected, min_points: int = 5) -> dict:
    """name -> [Entry]: every box of a detected class (source class ids `detected`) with at
    least min_points points, over `frames` (an iterable of Frames with boxes)."""
    db = {}
    for f in frames:
        if f.boxes is None:
            continue
        for j in range(len(f.boxes)):
            if int(f.boxes.cls[j]) not in detected:
                continue
            m = points_in_box(f.points, f.boxes.center[j], f.boxes.size[j], f.boxes.yaw[j])
            if m.sum() >= min_points:
                n = names[int(f.boxes.cls[j])]
                db.setdefault(n, []).append(Entry(n, f.boxes.select([j]), f.points[m], f.features[m]))
    return db


def _bev(box: Boxes):
    return bev_corners(box.center[:, :2], box.size[:, 1], box.size[:, 0], box.yaw)


def paste(points, features, boxes: Boxes, db: dict, names, groups: dict, rng):
    """(points, features, boxes) of one scan with database boxes pasted (see the module text)."""
    have = [names[int(c)] for c in boxes.cls]
    kept = list(_bev(boxes))
    chosen = []
    for name, want in groups.items():
        pool = db.get(name, [])
        n = int(want) - have.count(name)
        if n <= 0 or not pool:
            continue
        for k in rng.permutation(len(pool))[:n]:
            e = pool[int(k)]
            corners = _bev(e.box)[0]
            if any(rotated_iou(corners, other) > 0 for other in kept):
                continue           # collides with a box already in the scan
            kept.append(corners)
            chosen.append(e)
    if not chosen:
        return points, features, boxes
    inside = np.zeros(len(points), bool)
    for e in chosen:
        inside |= points_in_box(points, e.box.center[0], e.box.size[0], e.box.yaw[0])
    pts = np.concatenate([points[~inside]] + [e.points for e in chosen]).astype(points.dtype)
    feats = np.concatenate([features[~inside]] + [e.features for e in chosen]).astype(features.dtype)
    fields = ("center", "size", "yaw", "velocity", "cls", "instance", "attribute")
    out = Boxes(*(np.concatenate([getattr(boxes, f)] + [getattr(e.box, f) for e in chosen]) for f in fields))
    return pts, feats, out
