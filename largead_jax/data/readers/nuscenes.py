"""nuScenes (v1.0-mini / v1.0-trainval) without nuscenes-devkit (which pins numpy < 2).

Reads the JSON tables, the LIDAR_TOP key frames (`.pcd.bin`, 5 float32: x, y, z, intensity
0..255, ring), the 6 cameras of each key frame in SLidR's order, and lidarseg labels mapped to
the 16 evaluation classes. Calibration follows the devkit: lidar -> ego (lidar's
calibrated_sensor), ego -> global (ego pose at the lidar time), global -> ego (ego pose at the
camera time, inverted), ego -> camera (camera's calibrated_sensor, inverted); quaternions are
(w, x, y, z). Frames of a scene are its key frames in order, so temporal pairs are consecutive
key frames. Splits by scene: v1.0-mini's are built in; for v1.0-trainval pass `split_file`, a
JSON {"train": [scene names], "val": [...]} (e.g. dumped from the devkit's
create_splits_scenes()).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ...common.files import load_json
from ..frame import Camera, Frame
from .common import ItemSource, ReaderError, apply_lut, lookup_table, read_float32, read_image, read_labels, transform

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")
CLASS_NAMES = ("ignore", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
               "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain",
               "manmade", "vegetation")
# raw lidarseg index (category.json "index") -> evaluation class; the rest -> 0 (ignore)
RAW_TO_EVAL = {9: 1, 14: 2, 15: 3, 16: 3, 17: 4, 18: 5, 21: 6, 2: 7, 3: 7, 4: 7, 6: 7, 12: 8, 22: 9, 23: 10,
               24: 11, 25: 12, 26: 13, 27: 14, 28: 15, 30: 16}
LUT = lookup_table(RAW_TO_EVAL, size=32)
VEHICLE_CLASSES = (2, 3, 4, 5, 6, 9, 10)   # bicycle, bus, car, construction vehicle, motorcycle, trailer, truck
MINI_SPLITS = {"train": ["scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077",
                         "scene-1094", "scene-1100"],
               "val": ["scene-0103", "scene-0916"]}
TABLES = ("sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor", "scene")


def _load_table(path: Path) -> list:
    data = load_json(path, "nuScenes table", ReaderError)
    if not isinstance(data, list):
        raise ReaderError(f"{path}: a nuScenes table is a JSON list, got {type(data).__name__}")
    return data


class NuScenesSource(ItemSource):
    def __init__(self, root, split: str = "train", version: str = "v1.0-mini", split_file=None, cameras: bool = True,
                 lidarseg: bool = True):
        self.root, self.version, self.with_cameras = Path(root), version, cameras
        tdir = self.root / version
        names = self._split_scenes(split, split_file)
        self.t = {name: {r["token"]: r for r in _load_table(tdir / f"{name}.json")} for name in TABLES}
        self.seg = {}
        if lidarseg:
            self.seg = {r["sample_data_token"]: r["filename"] for r in _load_table(tdir / "lidarseg.json")}
        channel = {}
        for tok, cs in self.t["calibrated_sensor"].items():
            channel[tok] = self._get("sensor", cs["sensor_token"], f"sensor of calibrated_sensor {tok}")["channel"]
        self.keyframes = {}
        for sd in self.t["sample_data"].values():
            if sd.get("is_key_frame"):
                self.keyframes[(sd["sample_token"], channel[self._get_cs(sd)["token"]])] = sd
        self.items = []
        for scene in self.t["scene"].values():  # table order
            if scene["name"] not in names:
                continue
            tok, k = scene["first_sample_token"], 0
            while tok:
                self.items.append((scene["name"], k, tok))
                tok = self._get("sample", tok, "scene walk")["next"]
                k += 1
        missing = set(names) - {s["name"] for s in self.t["scene"].values()}
        if missing and split_file is not None:
            raise ReaderError(f"{split_file}: scenes {sorted(missing)[:5]} of split {split!r} are not in {tdir}/scene.json")

    def _split_scenes(self, split, split_file):
        if split_file is not None:
            splits = load_json(split_file, "split file", ReaderError)
            if split not in splits:
                raise ReaderError(f"{split_file}: no split {split!r} (has {sorted(splits)})")
            return set(splits[split])
        if self.version.endswith("mini"):
            if split not in MINI_SPLITS:
                raise ReaderError(f"nuScenes mini has splits {sorted(MINI_SPLITS)}, not {split!r}")
            return set(MINI_SPLITS[split])
        raise ReaderError(f"{self.root / self.version}: pass split_file= (JSON of scene names per split) for "
                          f"{self.version}; only v1.0-mini's splits are built in")

    def _get(self, table, token, what):
        try:
            return self.t[table][token]
        except KeyError:
            raise ReaderError(f"{self.root / self.version / table}.json: no record {token!r} ({what})") from None

    def _get_cs(self, sd):
        return self._get("calibrated_sensor", sd["calibrated_sensor_token"], f"calibration of {sd['filename']}")

    def __getitem__(self, i) -> Frame:
        scene, k, sample_tok = self.items[int(i)]
        lid = self.keyframes.get((sample_tok, "LIDAR_TOP"))
        if lid is None:
            raise ReaderError(f"{self.root / self.version}/sample_data.json: sample {sample_tok} has no LIDAR_TOP key frame")
        path = self.root / lid["filename"]
        raw = read_float32(path, 5)
        lidar_ego = transform(self._get_cs(lid)["translation"], self._get_cs(lid)["rotation"])
        ep = self._get("ego_pose", lid["ego_pose_token"], f"ego pose of {lid['filename']}")
        ego_global = transform(ep["translation"], ep["rotation"])
        labels = None
        if self.seg:
            if lid["token"] not in self.seg:
                raise ReaderError(f"{self.root / self.version}/lidarseg.json: no labels for {lid['filename']}")
            lpath = self.root / self.seg[lid["token"]]
            labels = apply_lut(LUT, read_labels(lpath, np.uint8, len(raw)), lpath)
        cams = []
        for ch in CAMERAS if self.with_cameras else ():
            sd = self.keyframes.get((sample_tok, ch))
            if sd is None:
                raise ReaderError(f"{self.root / self.version}/sample_data.json: sample {sample_tok} has no {ch} key frame")
            cs = self._get_cs(sd)
            if not cs.get("camera_intrinsic"):
                raise ReaderError(f"{self.root / self.version}/calibrated_sensor.json: {cs['token']} ({ch}) has no "
                                  f"camera_intrinsic")
            epc = self._get("ego_pose", sd["ego_pose_token"], f"ego pose of {sd['filename']}")
            T = (np.linalg.inv(transform(cs["translation"], cs["rotation"]))
                 @ np.linalg.inv(transform(epc["translation"], epc["rotation"])) @ ego_global @ lidar_ego)
            cams.append(Camera(ch, read_image(self.root / sd["filename"]), np.asarray(cs["camera_intrinsic"]), T))
        return Frame(points=raw[:, :3], features=raw[:, 3:5], cameras=cams, pose=ego_global @ lidar_ego,
                     timestamp=lid["timestamp"] / 1e6, source="nuscenes", labels=labels, sequence=scene, index=k,
                     feature_names=("intensity", "ring"))
