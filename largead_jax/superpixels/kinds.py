"""The superpixel kinds a frame can be cut into, and where each comes from."""
from __future__ import annotations

import zlib

from .simulated_vfm import simulated_vfm
from .slic import slic_superpixels
from .vfm_files import load_vfm_masks

SUPERPIXEL_KINDS = ("slic", "sam", "seem")


def superpixel_maps(frame, kind: str, slic_cfg=None, vfm_dir=None):
    """(id maps per camera, classes per camera or None) for one frame. SLIC runs on the image;
    the VFM kinds come from the renderer's buffers (the embedded scenes, simulated_vfm.py) or
    from masks computed offline and imported from `vfm_dir` (vfm_files.py) for real datasets."""
    if kind == "slic":
        kw = dict(slic_cfg or {})
        return [slic_superpixels(c.image, **kw) for c in frame.cameras], None
    if kind in ("sam", "seem"):
        if all(c.semantic is not None for c in frame.cameras):
            out = [simulated_vfm(c, kind, image_seed(frame, c)) for c in frame.cameras]
        elif vfm_dir:
            out = [load_vfm_masks(vfm_dir, kind, frame.item, c.name, c.hw) for c in frame.cameras]
        else:
            raise ValueError(f"source {frame.source}: '{kind}' superpixels need VFM masks computed offline; set the "
                             f"source's vfm_dir (see largead_jax/superpixels/vfm_files.py)")
        maps = [m for m, _ in out]
        return maps, (None if kind == "sam" else [c for _, c in out])
    raise ValueError(f"unknown superpixel kind {kind!r}; choose from {SUPERPIXEL_KINDS}")


def image_seed(frame, camera) -> int:
    """The simulated VFM's draws for one image: fixed by the source, the frame and the camera."""
    return zlib.crc32(f"{frame.source}/{frame.item}/{camera.name}".encode())
