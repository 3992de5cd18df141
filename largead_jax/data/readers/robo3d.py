"""Robo3D's released corrupted sets, read as the robustness job's corrupted scans instead of
generating them (downstream/corruptions.py). The layout of Robo3D's data-preparation notes:

    SemanticKITTI-C/<corruption>/<level>/velodyne/NNNNNN.bin   (float32 x, y, z, remission)
                                        /labels/NNNNNN.label   (uint32, SemanticKITTI's ids)
    nuScenes-C/<corruption>/<level>/samples/LIDAR_TOP/<file>.pcd.bin
                                   /lidarseg/v1.0-trainval/<token>_lidarseg.bin

with <corruption> one of the eight (fog, wet_ground, snow, motion_blur, beam_missing,
crosstalk, incomplete_echo, cross_sensor) and <level> light / moderate / heavy. A
SemanticKITTI-C folder is read on its own (the scans of the validation sequence; labels by
the source's label map); a nuScenes-C folder keeps the original relative paths, so it is read
through the source's own tables (its val split) with the files taken from the set.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..frame import Frame
from ..sources import source_kind
from .common import ItemSource, ReaderError, apply_lut, check_frame, lookup_table, read_float32, read_labels
from .kitti_format import CLASS_NAMES, LEARNING_MAP, load_label_map, scan_number

FORMATS = ("semantickitti", "nuscenes")


class KittiCSet(ItemSource):
    """The scans of one SemanticKITTI-C corruption and level."""

    def __init__(self, folder, label_map=None, name: str = "semantickitti"):
        self.root, self.name = Path(folder), name
        lm = load_label_map(label_map) if label_map else {"learning_map": LEARNING_MAP, "names": CLASS_NAMES}
        self.lut, self.num_classes = lookup_table(lm["learning_map"]), len(lm["names"] or CLASS_NAMES)
        if not (self.root / "velodyne").is_dir():
            raise ReaderError(f"{self.root / 'velodyne'}: missing scan folder of this corrupted set")
        if not (self.root / "labels").is_dir():
            raise ReaderError(f"{self.root / 'labels'}: missing label folder of this corrupted set (scoring needs it)")
        self.items = [("c", scan_number(p), p) for p in sorted((self.root / "velodyne").glob("*.bin"))]
        if not self.items:
            raise ReaderError(f"{self.root / 'velodyne'}: no scans")

    def inputs(self, i) -> list[Path]:
        p = self.items[int(i)][2]
        return [p, self.root / "labels" / f"{p.stem}.label"]

    def __getitem__(self, i) -> Frame:
        _, k, path = self.items[int(i)]
        raw = read_float32(path, 4)
        lpath = self.root / "labels" / f"{path.stem}.label"
        labels = apply_lut(self.lut, read_labels(lpath, np.uint32, len(raw)) & 0xFFFF, lpath)
        frame = Frame(points=raw[:, :3], features=raw[:, 3:4], cameras=[], pose=np.eye(4), timestamp=0.0,
                      source=self.name, labels=labels, sequence="c", index=k, feature_names=("intensity",))
        return check_frame(frame, path, num_classes=self.num_classes)


def corrupted_set(root, corruption: str, level: str, src_cfg):
    """The frames of one corruption and level of a Robo3D set at `root`, for the probed source
    `src_cfg` (a config.data.sources entry: nuscenes or a KITTI-format set)."""
    folder = Path(root) / corruption / level
    if not folder.is_dir():
        raise ReaderError(f"{folder}: missing (a Robo3D set holds <corruption>/<level>/ folders: robustness."
                          f"corrupted_root)")
    options = dict(src_cfg.options)
    if src_cfg.name == "nuscenes":
        from .nuscenes import NuScenesSource

        return NuScenesSource(src_cfg.root, split="val", cameras=False, files_root=folder,
                              **{k: v for k, v in options.items() if k in ("version", "split_file", "panoptic")})
    if source_kind(src_cfg.name).family in ("synthetic", "waymo"):
        raise ReaderError(f"robustness.corrupted_root: Robo3D's sets are {FORMATS}-format, the probed source is "
                          f"{src_cfg.name}")
    return KittiCSet(folder, options.get("label_map"), src_cfg.name)
