"""The superpixel kinds a frame can be cut into, and where each comes from."""
from __future__ import annotations

import zlib

import cv2
import numpy as np

from .simulated_vfm import simulated_vfm
from .slic import slic_superpixels
from .vfm_files import load_vfm_masks

SUPERPIXEL_KINDS = ("slic", "sam", "seem")


def working_hw(hw, max_pixels: int) -> tuple[int, int]:
    """The size superpixels are computed and stored at: the image's own, or, when it has more
    than max_pixels pixels (> 0), that size scaled (aspect kept) to about max_pixels pixels."""
    h, w = (int(v) for v in hw)
    if max_pixels <= 0 or h * w <= max_pixels:
        return h, w
    s = (max_pixels / (h * w)) ** 0.5
    return max(1, int(round(h * s))), max(1, int(round(w * s)))


def resize_ids(ids, hw) -> np.ndarray:
    """An id map resized to hw = (H, W) by nearest neighbour (ids are labels, not intensities)."""
    ids = np.asarray(ids, np.int32)
    if ids.shape == tuple(hw):
        return ids
    return cv2.resize(ids, (int(hw[1]), int(hw[0])), interpolation=cv2.INTER_NEAREST)


def superpixel_maps(frame, kind: str, settings=None, vfm_dir=None):
    """(id maps per camera, classes per camera or None) for one frame. SLIC runs on the image;
    the VFM kinds come from the renderer's buffers (the embedded scenes, simulated_vfm.py) or
    from masks computed offline and imported from `vfm_dir` (vfm_files.py) for real datasets.
    settings: SLIC's parameters and `max_pixels`, the working resolution (working_hw): SLIC runs
    on the image shrunk to it (INTER_AREA), masks are shrunk to it (nearest); every consumer
    resizes the maps to the size it needs (resize_ids)."""
    kw = dict(settings or {})
    max_pixels = int(kw.pop("max_pixels", 0))
    if kind == "slic":
        out = []
        for c in frame.cameras:
            h, w = working_hw(c.hw, max_pixels)
            img = c.image if (h, w) == tuple(c.hw) else cv2.resize(c.image, (w, h), interpolation=cv2.INTER_AREA)
            out.append(slic_superpixels(img, **kw))
        return out, None
    if kind in ("sam", "seem"):
        if all(c.semantic is not None for c in frame.cameras):
            out = [simulated_vfm(c, kind, image_seed(frame, c)) for c in frame.cameras]
        elif vfm_dir:
            out = [load_vfm_masks(vfm_dir, kind, frame.item, c.name, c.hw) for c in frame.cameras]
        else:
            raise ValueError(f"source {frame.source}: '{kind}' superpixels need VFM masks computed offline; set the "
                             f"source's vfm_dir (see largead_jax/superpixels/vfm_files.py)")
        maps = [resize_ids(m, working_hw(c.hw, max_pixels)) for (m, _), c in zip(out, frame.cameras)]
        return maps, (None if kind == "sam" else [c for _, c in out])
    raise ValueError(f"unknown superpixel kind {kind!r}; choose from {SUPERPIXEL_KINDS}")


def image_seed(frame, camera) -> int:
    """The simulated VFM's draws for one image: fixed by the source, the frame and the camera."""
    return zlib.crc32(f"{frame.source}/{frame.item}/{camera.name}".encode())
