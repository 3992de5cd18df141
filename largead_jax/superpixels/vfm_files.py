"""VFM masks computed offline (SAM, SEEM, ...) for a real dataset, read at preparation time.

Run the VFM elsewhere and save, per camera image, under a folder given as the source's
`vfm_dir` (config.data.sources.<key>.vfm_dir):

    <vfm_dir>/sam/<item>_<camera>.json     SAM automatic mask generator output: a JSON list of
                                           {"segmentation": RLE or HxW bool list, "area", ...}
    <vfm_dir>/seem/<item>_<camera>.png     panoptic id map (8 or 16 bit; 0 = void)
    <vfm_dir>/seem/<item>_<camera>.json    its segments_info: [{"id", "category_id"}, ...]

`<item>` is the prepared item name `<sequence>_<index:06d>` (e.g. `scene-0061_000003`,
`08_000120`) and `<camera>` the camera name the reader gives (CAM_FRONT, image_2, FRONT).
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from ..common.files import checked_file
from ..data.readers.common import ReaderError, image_size
from .vfm_import import MAX_PIXELS, panoptic_to_ids, sam_masks_to_ids


class VFMFileError(ReaderError):
    """An imported VFM mask file is missing, unreadable or inconsistent with its image."""


def vfm_paths(vfm_dir, kind: str, item: str, camera: str) -> tuple[Path, Path]:
    base = Path(vfm_dir) / kind / f"{item}_{camera}"
    return base.with_suffix(".json"), base.with_suffix(".png")


def load_vfm_masks(vfm_dir, kind: str, item: str, camera: str, hw) -> tuple[np.ndarray, np.ndarray | None]:
    """(ids (H, W) int32 with -1 = none, class per id or None) of one camera image."""
    js, png = vfm_paths(vfm_dir, kind, item, camera)
    if kind == "sam":
        if not js.exists():
            raise VFMFileError(f"{js}: missing SAM masks for {item} / {camera}")
        try:
            masks = json.loads(checked_file(js, "SAM mask list", VFMFileError).read_text())
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
            raise VFMFileError(f"{js}: not a SAM mask list ({e})") from None
        try:
            ids = sam_masks_to_ids(masks, tuple(hw))
        except (ValueError, KeyError, TypeError) as e:
            raise VFMFileError(f"{js}: {e}") from None
        return ids, None
    if kind == "seem":
        if not png.exists():
            raise VFMFileError(f"{png}: missing panoptic id map for {item} / {camera}")
        data = checked_file(png, "panoptic id map", VFMFileError).read_bytes()
        size = image_size(data)  # checked before the PNG is decoded
        if size is None:
            raise VFMFileError(f"{png}: not a PNG")
        if size != tuple(hw) or size[0] * size[1] > MAX_PIXELS:
            raise VFMFileError(f"{png}: id map {size} differs from the image {tuple(hw)}")
        id_map = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if id_map is None or id_map.ndim != 2:
            raise VFMFileError(f"{png}: not a single-channel panoptic id map")
        if id_map.shape != tuple(hw):
            raise VFMFileError(f"{png}: id map {id_map.shape} differs from the image {tuple(hw)}")
        try:
            info = json.loads(checked_file(js, f"segments_info of {png.name}", VFMFileError).read_text())
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
            raise VFMFileError(f"{js}: not a segments_info list ({e})") from None
        try:
            return panoptic_to_ids(id_map, info)
        except (ValueError, KeyError, TypeError) as e:
            raise VFMFileError(f"{png}: {e}") from None
    raise ValueError(f"no imported-mask format for superpixel kind {kind!r} ('sam' or 'seem')")
