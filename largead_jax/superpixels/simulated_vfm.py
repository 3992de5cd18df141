"""A stand-in for a vision foundation model on the procedural scenes.

Real SAM / SEEM cannot run here (no weights can be downloaded). The renderer knows which
surface every pixel shows, so object-level masks come from its buffers:
- "sam": fine, class-agnostic over-segmentation — every primitive face and every 8 m x 4 m
  ground cell is its own mask (SAM splits objects into parts and stuff into regions).
- "seem": coarse panoptic segmentation with a class per mask — one mask per thing instance and
  one per stuff class in the image.
It is idealised (boundaries are exact); treat results on it as an upper bound of what a real VFM
gives, and use the importers in vfm_import.py for real masks.
"""
from __future__ import annotations

import numpy as np

from ..data.frame import Camera
from ..data.synthetic.classes import THING_CLASSES


def simulated_vfm(camera: Camera, mode: str):
    """(ids (H, W) int32 with -1 = no mask, class per id (M,) int32 or None)."""
    if camera.part is None or camera.semantic is None or camera.instance is None:
        raise ValueError(f"camera {camera.name}: the simulated VFM needs renderer buffers (synthetic sources only)")
    if mode == "sam":
        key = camera.part.astype(np.int64)
    elif mode == "seem":
        sem = camera.semantic.astype(np.int64)
        thing = np.isin(sem, THING_CLASSES)
        key = np.where(thing, 1000 + camera.instance.astype(np.int64), sem)
        key = np.where(sem < 0, -1, key)
    else:
        raise ValueError(f"unknown simulated VFM mode {mode!r}: 'sam' or 'seem'")
    valid = key >= 0
    uniq, inv = np.unique(key[valid], return_inverse=True)
    ids = np.full(key.shape, -1, np.int32)
    ids[valid] = inv
    if mode == "sam":
        return ids, None
    # class of each mask: the semantic class of its pixels (constant within a mask by construction)
    cls = np.zeros(len(uniq), np.int32)
    cls[inv] = camera.semantic[valid]
    return ids, cls
