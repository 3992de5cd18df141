"""Superpoints: per LiDAR point, the superpixel its projection lands in (-1 when unmatched).
The one assignment of points to superpixels: the data report, the pictures and the
pretraining loader all call `superpoints`.

Superpixel ids are made unique within a sample in one of two ways (config `id_mode`):
- "per_image" (SLidR): each image's ids get an offset of their own.
- "per_class" (SuperFlow): masks that carry a class are pooled by class across the cameras of
  the sample, so every "car" mask of the six images is one superpixel. Needs classes.
Ids are either packed (`capacity=None`: image offsets are the id counts of the images before
it, classes are numbered in the order of the classes present) or laid out at static positions
(`capacity=S`, what a jit step needs: image c's ids start at c * S, a class's id is the class
itself; ids >= S are dropped and counted in `dropped`).
A point seen by several cameras takes the superpixel of the first camera that sees it (camera
order of the frame), so each point belongs to exactly one superpoint.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..data.projection import Projection


@dataclasses.dataclass
class SuperpixelSet:
    pixel_ids: list          # per camera, (H, W) int32 sample-level ids, -1 = none
    point_ids: np.ndarray    # (N,) int32 sample-level ids, -1 = none
    num_segments: int        # ids are in [0, num_segments)
    classes: np.ndarray | None = None  # (num_segments,) class per id in packed per_class mode
    dropped: int = 0         # distinct ids over the static capacity, per image, summed


def _static(m, capacity: int, base: int):
    """ids >= capacity -> -1 (counted as distinct ids), then shifted by base."""
    over = m >= capacity
    dropped = len(np.unique(m[over])) if over.any() else 0
    return np.where((m >= 0) & ~over, m + base, -1), dropped


def superpoints(num_points: int, projections: list[Projection], id_maps: list[np.ndarray],
                classes: list | None = None, id_mode: str = "per_image", capacity: int | None = None) -> SuperpixelSet:
    if len(projections) != len(id_maps):
        raise ValueError(f"{len(projections)} projections but {len(id_maps)} superpixel maps")
    maps, dropped, seg_classes = [], 0, None
    if id_mode == "per_image":
        offset = 0
        for c, m in enumerate(id_maps):
            m = np.asarray(m, np.int64)
            if capacity is None:
                maps.append(np.where(m >= 0, m + offset, -1))
                offset += int(m.max()) + 1 if (m >= 0).any() else 0
            else:
                m, n = _static(m, capacity, c * capacity)
                maps.append(m)
                dropped += n
        total = offset if capacity is None else capacity * len(id_maps)
    elif id_mode == "per_class":
        if classes is None or any(c is None for c in classes):
            raise ValueError("id_mode='per_class' needs a class for every mask (e.g. SEEM-like superpixels)")
        present = np.unique(np.concatenate([np.asarray(c, np.int64) for c in classes])) if classes else np.zeros(0)
        for m, c in zip(id_maps, classes):
            m = np.asarray(m, np.int64)
            c = np.asarray(c, np.int64)
            if (m >= 0).any() and m.max() >= len(c):
                raise ValueError(f"superpixel id {int(m.max())} has no class ({len(c)} classes given)")
            cls = np.where(m >= 0, c[np.maximum(m, 0)] if len(c) else -1, -1)
            if capacity is None:
                maps.append(np.where(cls >= 0, np.searchsorted(present, cls), -1))
            else:
                cls, n = _static(cls, capacity, 0)
                maps.append(cls)
                dropped += n
        if capacity is None:
            total, seg_classes = len(present), present.astype(np.int32)
        else:
            total = capacity
    else:
        raise ValueError(f"unknown id_mode {id_mode!r}: 'per_image' or 'per_class'")
    point_ids = np.full(num_points, -1, np.int64)
    for proj, m in zip(projections, maps):
        if m.shape[0] <= proj.pixels[:, 0].max(initial=-1) or m.shape[1] <= proj.pixels[:, 1].max(initial=-1):
            raise ValueError(f"camera {proj.camera}: superpixel map {m.shape} smaller than the projected pixels")
        sp = m[proj.pixels[:, 0], proj.pixels[:, 1]]
        free = point_ids[proj.point_idx] < 0
        point_ids[proj.point_idx[free]] = sp[free]
    return SuperpixelSet([m.astype(np.int32) for m in maps], point_ids.astype(np.int32), int(total), seg_classes,
                         int(dropped))
