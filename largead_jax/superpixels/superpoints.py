"""Superpoints: per LiDAR point, the superpixel its projection lands in (-1 when unmatched).

Superpixel ids are made unique within a sample in one of two ways (config `id_mode`):
- "per_image" (SLidR): image c's ids are offset by the number of ids of images 0..c-1.
- "per_class" (SuperFlow): masks that carry a class are pooled by class across the cameras of
  the sample, so every "car" mask of the six images is one superpixel. Needs classes.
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
    classes: np.ndarray | None = None  # (num_segments,) class per id in per_class mode


def superpoints(num_points: int, projections: list[Projection], id_maps: list[np.ndarray],
                classes: list | None = None, id_mode: str = "per_image") -> SuperpixelSet:
    if len(projections) != len(id_maps):
        raise ValueError(f"{len(projections)} projections but {len(id_maps)} superpixel maps")
    if id_mode == "per_image":
        maps, offset = [], 0
        for m in id_maps:
            m = np.asarray(m, np.int64)
            maps.append(np.where(m >= 0, m + offset, -1))
            offset += int(m.max()) + 1 if (m >= 0).any() else 0
        total, seg_classes = offset, None
    elif id_mode == "per_class":
        if classes is None or any(c is None for c in classes):
            raise ValueError("id_mode='per_class' needs a class for every mask (e.g. SEEM-like superpixels)")
        present = np.unique(np.concatenate([np.asarray(c, np.int64) for c in classes])) if classes else np.zeros(0)
        maps = []
        for m, c in zip(id_maps, classes):
            m = np.asarray(m, np.int64)
            c = np.asarray(c, np.int64)
            if (m >= 0).any() and m.max() >= len(c):
                raise ValueError(f"superpixel id {int(m.max())} has no class ({len(c)} classes given)")
            maps.append(np.where(m >= 0, np.searchsorted(present, c[np.maximum(m, 0)]), -1))
        total, seg_classes = len(present), present.astype(np.int32)
    else:
        raise ValueError(f"unknown id_mode {id_mode!r}: 'per_image' or 'per_class'")
    point_ids = np.full(num_points, -1, np.int64)
    for proj, m in zip(projections, maps):
        if m.shape[0] <= proj.pixels[:, 0].max(initial=-1) or m.shape[1] <= proj.pixels[:, 1].max(initial=-1):
            raise ValueError(f"camera {proj.camera}: superpixel map {m.shape} smaller than the projected pixels")
        sp = m[proj.pixels[:, 0], proj.pixels[:, 1]]
        free = point_ids[proj.point_idx] < 0
        point_ids[proj.point_idx[free]] = sp[free]
    return SuperpixelSet([m.astype(np.int32) for m in maps], point_ids.astype(np.int32), int(total), seg_classes)
