"""Drawing primitives shared by every picture (numpy + OpenCV, RGB uint8 arrays)."""
from __future__ import annotations

import cv2
import numpy as np
from skimage.segmentation import find_boundaries


def id_colours(ids: np.ndarray, none_colour=(60, 60, 60)) -> np.ndarray:
    """A stable pseudo-random colour per integer id (-1 -> none_colour)."""
    ids = np.asarray(ids, np.int64)
    h = (ids * 2654435761) & 0xFFFFFF
    col = np.stack([(h >> 16) & 255, (h >> 8) & 255, h & 255], -1).astype(np.uint8)
    col = np.maximum(col, 40)
    col[ids < 0] = none_colour
    return col


def depth_colours(depth: np.ndarray, max_depth: float = 50.0) -> np.ndarray:
    """Turbo colour map of depth (near = blue/green, far = red)."""
    d = np.clip(np.asarray(depth) / max_depth, 0, 1)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]
    return lut[(d * 255).astype(np.int64)]


def camera_overlay(image: np.ndarray, superpixel_ids: np.ndarray | None, pixels: np.ndarray,
                   colours: np.ndarray, radius: int = 1) -> np.ndarray:
    """Image with superpixel boundaries (white) and points drawn at (row, col) pixels."""
    out = image.copy()
    if superpixel_ids is not None:
        out[find_boundaries(superpixel_ids, mode="inner")] = (255, 255, 255)
    for (r, c), col in zip(np.asarray(pixels), np.asarray(colours)):
        cv2.circle(out, (int(c), int(r)), radius, tuple(int(v) for v in col), -1)
    return out


def bev(points: np.ndarray, colours: np.ndarray, extent: float = 40.0, size: int = 800,
        background=(20, 20, 20), dot: int = 2, ego=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Bird's-eye view centred on the origin: x forward is up, y left is left. `ego` = (x, y,
    yaw) of the sensor in these coordinates, drawn as a 1.6 x 3.2 m box (a frame drawn in
    another frame's coordinates has its sensor elsewhere)."""
    img = np.full((size, size, 3), background, np.uint8)
    pts = np.asarray(points)
    scale = size / (2 * extent)
    col = (size / 2 - pts[:, 1] * scale).astype(np.int64)
    row = (size / 2 - pts[:, 0] * scale).astype(np.int64)
    ok = (col >= 0) & (col < size) & (row >= 0) & (row < size)
    order = np.argsort(pts[ok, 2])  # higher points drawn last
    r, cc, colr = row[ok][order], col[ok][order], np.asarray(colours)[ok][order]
    for dr in range(dot):
        for dc in range(dot):
            img[np.minimum(r + dr, size - 1), np.minimum(cc + dc, size - 1)] = colr
    ex, ey, yaw = (float(v) for v in ego)
    corners = np.array([[1.6, 0.8], [1.6, -0.8], [-1.6, -0.8], [-1.6, 0.8]])  # (forward, left) metres
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    xy = corners @ rot.T + (ex, ey)
    poly = np.stack([size / 2 - xy[:, 1] * scale, size / 2 - xy[:, 0] * scale], 1)  # (col, row)
    cv2.polylines(img, [np.round(poly).astype(np.int32)], True, (255, 255, 255), 1)
    return img


def draw_boxes(img: np.ndarray, boxes, colour=(70, 130, 255), extent: float = 40.0) -> np.ndarray:
    """Box footprints (data.frame.Boxes, LiDAR frame) drawn on a bev() image of the same extent,
    with a tick from the centre towards the heading."""
    size = img.shape[0]
    scale = size / (2 * extent)
    out = img.copy()
    for c, (w, l, _), yaw in zip(boxes.center, boxes.size, boxes.yaw):
        corners = np.array([[l / 2, w / 2], [l / 2, -w / 2], [-l / 2, -w / 2], [-l / 2, w / 2], [0, 0], [l / 2, 0]])
        rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        xy = corners @ rot.T + c[:2]
        px = np.round(np.stack([size / 2 - xy[:, 1] * scale, size / 2 - xy[:, 0] * scale], 1)).astype(np.int32)
        cv2.polylines(out, [px[:4]], True, tuple(int(v) for v in colour), 1)
        cv2.line(out, tuple(int(v) for v in px[4]), tuple(int(v) for v in px[5]), tuple(int(v) for v in colour), 1)
    return out


def save_png(path, rgb: np.ndarray) -> None:
    path = str(path)
    if not cv2.imwrite(path, cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: could not write PNG")


def class_palette(num_classes: int) -> np.ndarray:
    """(num_classes, 3) colours: the embedded palette, extended with stable id colours for
    label spaces with more classes (nuScenes 17, SemanticKITTI 20, Waymo 23)."""
    from ..data.synthetic.classes import PALETTE

    base = np.asarray(PALETTE, np.uint8)
    if num_classes <= len(base):
        return base[:num_classes]
    return np.concatenate([base, id_colours(np.arange(len(base), num_classes) * 7919)])
