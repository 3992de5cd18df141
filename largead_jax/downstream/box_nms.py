"""Non-maximum suppression of decoded boxes in the bird's-eye view, as OpenPCDet's CenterHead
post-processing runs it on nuScenes (NMS_CONFIG of cbgs_voxel01_res3d_centerpoint: rotated BEV
IoU above 0.2 suppresses, at most 1000 candidates in and 83 boxes out per head), and the
nuScenes devkit's cap of 500 boxes per sample.

The rotated IoU clips one box's rectangle by the other's (Sutherland-Hodgman; both convex) and
takes the shoelace area of what remains. Pairs whose circumscribed circles do not meet are
skipped without clipping, so a scan's few hundred candidates cost milliseconds on the host.
"""
from __future__ import annotations

import numpy as np

DEVKIT_MAX_BOXES = 500   # nuScenes detection evaluation: at most this many boxes per sample


def bev_corners(center_xy, length, width, yaw) -> np.ndarray:
    """(N, 4, 2) corners, counter-clockwise, of boxes whose length lies along the heading yaw."""
    c, s = np.cos(yaw), np.sin(yaw)
    lx = np.array([0.5, -0.5, -0.5, 0.5])[None] * np.asarray(length)[:, None]
    wy = np.array([0.5, 0.5, -0.5, -0.5])[None] * np.asarray(width)[:, None]
    x = center_xy[:, :1] + lx * c[:, None] - wy * s[:, None]
    y = center_xy[:, 1:2] + lx * s[:, None] + wy * c[:, None]
    return np.stack([x, y], axis=-1)


def _area(poly) -> float:
    if len(poly) < 3:
        return 0.0
    p = np.asarray(poly)
    return 0.5 * abs(float(np.dot(p[:, 0], np.roll(p[:, 1], -1)) - np.dot(p[:, 1], np.roll(p[:, 0], -1))))


def _clip(subject, clip) -> list:
    """The part of convex polygon `subject` inside convex counter-clockwise polygon `clip`."""
    out = [tuple(p) for p in subject]
    for i in range(len(clip)):
        a, b = clip[i], clip[(i + 1) % len(clip)]
        ex, ey = b[0] - a[0], b[1] - a[1]
        side = [ex * (p[1] - a[1]) - ey * (p[0] - a[0]) for p in out]   # >= 0: inside (left of a -> b)
        nxt = []
        for j in range(len(out)):
            p, q, sp, sq = out[j], out[(j + 1) % len(out)], side[j], side[(j + 1) % len(out)]
            if sp >= 0:
                nxt.append(p)
            if (sp >= 0) != (sq >= 0):
                t = sp / (sp - sq)
                nxt.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
        out = nxt
        if not out:
            break
    return out


def rotated_iou(a_corners, b_corners) -> float:
    """Bird's-eye-view IoU of two rectangles given as (4, 2) counter-clockwise corners."""
    inter = _area(_clip(a_corners, b_corners))
    union = _area(a_corners) + _area(b_corners) - inter
    return inter / union if union > 0 else 0.0


def rotated_nms(boxes, scores, iou_threshold: float, pre_max: int, post_max: int) -> np.ndarray:
    """Indices of the boxes kept, best score first. boxes (N, >= 7) as x, y, z, w, l, h, yaw, ...
    Greedy: the best remaining box is kept and suppresses every later one whose rotated BEV IoU
    with it exceeds iou_threshold; at most pre_max candidates are considered, post_max kept."""
    order = np.argsort(-np.asarray(scores), kind="stable")[:pre_max]
    b = np.asarray(boxes, np.float64)[order]
    corners = bev_corners(b[:, :2], b[:, 4], b[:, 3], b[:, 6])
    radius = 0.5 * np.hypot(b[:, 3], b[:, 4])
    alive = np.ones(len(order), bool)
    keep = []
    for i in range(len(order)):
        if not alive[i]:
            continue
        keep.append(order[i])
        if len(keep) == post_max:
            break
        rest = np.flatnonzero(alive[i + 1:]) + i + 1
        near = rest[np.hypot(*(b[rest, :2] - b[i, :2]).T) < radius[rest] + radius[i]]
        for j in near:
            if rotated_iou(corners[i], corners[j]) > iou_threshold:
                alive[j] = False
    return np.asarray(keep, np.int64)
