"""nuScenes (v1.0-mini / v1.0-trainval) without nuscenes-devkit (which pins numpy < 2).

Reads the JSON tables, the LIDAR_TOP key frames (`.pcd.bin`, 5 float32: x, y, z, intensity
0..255, ring), the 6 cameras of each key frame in SLidR's order, and lidarseg labels mapped to
the 16 evaluation classes. Calibration follows the devkit: lidar -> ego (lidar's
calibrated_sensor), ego -> global (ego pose at the lidar time), global -> ego (ego pose at the
camera time, inverted), ego -> camera (camera's calibrated_sensor, inverted); quaternions are
(w, x, y, z). Frames of a scene are its key frames in order, so temporal pairs are consecutive
key frames. Splits by scene: v1.0-mini's are built in; for v1.0-trainval pass `split_file`, a
JSON {"train": [scene names], "val": [...]} (e.g. dumped from the devkit's
create_splits_scenes()). With `panoptic=True` the labels are Panoptic-nuScenes' (panoptic.json,
`panoptic/<version>/<token>_panoptic.npz`, key "data": label = raw category * 1000 + instance),
giving semantic classes as lidarseg does and instance ids on the thing classes. With `boxes=True`
the frames carry their `sample_annotation` boxes (see `_boxes`).

The tables are checked when the source opens: unique tokens in every table and unique scene
names, each scene's `next` chain acyclic and inside its scene. File names in the tables must
stay inside the dataset folder and name regular files; images must have the size their
sample_data record gives (checked from the header, before decoding).
"""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from ...common.files import load_json
from ..frame import Boxes, Camera, Frame
from .common import (ItemSource, ReaderError, apply_lut, check_frame, confined, lookup_table, read_float32, read_image,
                     read_labels, regular_file, transform)

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")
CLASS_NAMES = ("ignore", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
               "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain",
               "manmade", "vegetation")
# raw lidarseg index (category.json "index") -> evaluation class; the rest -> 0 (ignore)
RAW_TO_EVAL = {9: 1, 14: 2, 15: 3, 16: 3, 17: 4, 18: 5, 21: 6, 2: 7, 3: 7, 4: 7, 6: 7, 12: 8, 22: 9, 23: 10,
               24: 11, 25: 12, 26: 13, 27: 14, 28: 15, 30: 16}
LUT = lookup_table(RAW_TO_EVAL, size=32)
VEHICLE_CLASSES = (2, 3, 4, 5, 6, 9, 10)   # bicycle, bus, car, construction vehicle, motorcycle, trailer, truck
THING_CLASSES = tuple(range(1, 11))         # Panoptic-nuScenes things: the 10 detection classes
MINI_SPLITS = {"train": ["scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077",
                         "scene-1094", "scene-1100"],
               "val": ["scene-0103", "scene-0916"]}
TABLES = ("sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor", "scene")
BOX_TABLES = ("sample_annotation", "instance", "category", "attribute")
# category name -> detection class (the devkit's category_to_detection_name; the 10 names are
# eval classes 1..10 of CLASS_NAMES); every other category has no detection class
DETECTION_CLASS = {"movable_object.barrier": 1, "vehicle.bicycle": 2, "vehicle.bus.bendy": 3, "vehicle.bus.rigid": 3,
                   "vehicle.car": 4, "vehicle.construction": 5, "vehicle.motorcycle": 6,
                   "human.pedestrian.adult": 7, "human.pedestrian.child": 7, "human.pedestrian.construction_worker": 7,
                   "human.pedestrian.police_officer": 7, "movable_object.trafficcone": 8, "vehicle.trailer": 9,
                   "vehicle.truck": 10}
MAX_VELOCITY_DT = 1.5  # s, the devkit's box_velocity limit (doubled when both neighbours exist)


def _load_table(path: Path) -> list:
    data = load_json(path, "nuScenes table", ReaderError)
    if not isinstance(data, list) or not all(isinstance(r, dict) for r in data):
        raise ReaderError(f"{path}: a nuScenes table is a JSON list of records")
    return data


def _index(path: Path, rows: list, key: str = "token") -> dict:
    """key -> record, refusing records without the key and duplicates (one would silently win)."""
    out = {}
    for r in rows:
        if key not in r:
            raise ReaderError(f"{path}: a record has no {key!r}")
        if r[key] in out:
            raise ReaderError(f"{path}: duplicate {key} {r[key]!r}")
        out[r[key]] = r
    return out


class NuScenesSource(ItemSource):
    def __init__(self, root, split: str = "train", version: str = "v1.0-mini", split_file=None, cameras: bool = True,
                 lidarseg: bool = True, panoptic: bool = False, boxes: bool = False, files_root=None,
                 sweeps: int = 1):
        # files_root: where the scans and label files sit when not under root (a corrupted copy
        # of them in Robo3D's nuScenes-C layout keeps their relative paths; readers/robo3d.py)
        self.root, self.version, self.with_cameras = Path(root), version, cameras
        self.files = Path(files_root) if files_root else self.root
        # sweeps > 1: the key frame and the sweeps before it along sample_data's prev chain, in
        # the key frame's LiDAR frame, with a time_lag feature (the devkit's from_file_multisweep)
        if not (isinstance(sweeps, int) and 1 <= sweeps <= 100):
            raise ReaderError(f"nuScenes option sweeps={sweeps!r}: an integer in [1, 100] (10 for detection)")
        self.sweeps = sweeps
        self.tdir = tdir = self.root / version
        names = self._split_scenes(split, split_file)
        self.tables = sorted(tdir.glob("*.json")) + ([Path(split_file)] if split_file else [])
        self.t = {name: _index(tdir / f"{name}.json", _load_table(tdir / f"{name}.json")) for name in TABLES}
        _index(tdir / "scene.json", list(self.t["scene"].values()), "name")  # scene names name the items
        self.seg, self.panoptic = {}, bool(panoptic)
        table = "panoptic" if panoptic else "lidarseg"
        if lidarseg or panoptic:
            self.seg = {t: r["filename"] for t, r in
                        _index(tdir / f"{table}.json", _load_table(tdir / f"{table}.json"), "sample_data_token").items()}
        self.ann_of = None
        if boxes:
            self.t.update({n: _index(tdir / f"{n}.json", _load_table(tdir / f"{n}.json")) for n in BOX_TABLES})
            self.ann_of = {}
            for a in self.t["sample_annotation"].values():  # table order
                self.ann_of.setdefault(a.get("sample_token"), []).append(a)
            self.instance_id = {tok: k + 1 for k, tok in enumerate(self.t["instance"])}
        try:
            channel = {tok: self._get("sensor", cs["sensor_token"], f"sensor of calibrated_sensor {tok}")["channel"]
                       for tok, cs in self.t["calibrated_sensor"].items()}
            self.keyframes = {}
            for sd in self.t["sample_data"].values():
                if sd.get("is_key_frame"):
                    key = (sd["sample_token"], channel[self._get_cs(sd)["token"]])
                    if key in self.keyframes:
                        raise ReaderError(f"{tdir}/sample_data.json: sample {key[0]} has two {key[1]} key frames")
                    self.keyframes[key] = sd
            self.items = []
            for scene in self.t["scene"].values():  # table order
                if scene["name"] in names:
                    self.items += [(scene["name"], k, tok) for k, tok in enumerate(self._walk(scene))]
        except KeyError as e:
            raise ReaderError(f"{tdir}: a record lacks the field {e}") from None
        missing = set(names) - {s["name"] for s in self.t["scene"].values()}
        if missing and split_file is not None:
            raise ReaderError(f"{split_file}: scenes {sorted(missing)[:5]} of split {split!r} are not in {tdir}/scene.json")

    def _walk(self, scene) -> list:
        """The sample tokens of a scene along its `next` chain: no cycle, no step into another scene."""
        tok, seen, out = scene["first_sample_token"], set(), []
        while tok:
            if tok in seen:
                raise ReaderError(f"{self.tdir}/sample.json: the next chain of scene {scene['name']} loops at sample "
                                  f"{tok}")
            seen.add(tok)
            s = self._get("sample", tok, f"scene walk of {scene['name']}")
            if s.get("scene_token") != scene["token"]:
                raise ReaderError(f"{self.tdir}/sample.json: sample {tok} in the chain of scene {scene['name']} "
                                  f"belongs to scene {s.get('scene_token')}")
            out.append(tok)
            tok = s["next"]
        return out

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
        raise ReaderError(f"{self.tdir}: pass split_file= (JSON of scene names per split) for "
                          f"{self.version}; only v1.0-mini's splits are built in")

    def _get(self, table, token, what):
        try:
            return self.t[table][token]
        except KeyError:
            raise ReaderError(f"{self.tdir / table}.json: no record {token!r} ({what})") from None

    def _get_cs(self, sd):
        return self._get("calibrated_sensor", sd["calibrated_sensor_token"], f"calibration of {sd['filename']}")

    def _transform(self, table, rec):
        try:
            return transform(rec["translation"], rec["rotation"])
        except (ReaderError, KeyError) as e:
            raise ReaderError(f"{self.tdir / table}.json: record {rec.get('token')}: {e}") from None

    def describe(self, i) -> str:
        scene, k, sample_tok = self.items[int(i)]
        return f"{self.tdir}/sample.json: sample {sample_tok} ({scene} frame {k})"

    def inputs(self, i) -> list[Path]:
        """The tables (every frame depends on them), the scan, its labels and its images."""
        sample_tok = self.items[int(i)][2]
        out = list(self.tables)
        lid = self.keyframes.get((sample_tok, "LIDAR_TOP"))
        if lid is not None:
            out.append(self.files / lid["filename"])
            if lid["token"] in self.seg:
                out.append(self.files / self.seg[lid["token"]])
            sd = lid
            for _ in range(self.sweeps - 1):   # the sweeps the frame aggregates
                sd = self.t["sample_data"].get(sd.get("prev") or "")
                if sd is None:
                    break
                out.append(self.files / sd["filename"])
        for ch in CAMERAS if self.with_cameras else ():
            sd = self.keyframes.get((sample_tok, ch))
            out += [self.root / sd["filename"]] if sd is not None else []
        return out

    def __getitem__(self, i) -> Frame:
        try:
            return self._frame(i)
        except KeyError as e:
            raise ReaderError(f"{self.describe(i)}: a record lacks the field {e}") from None

    def _frame(self, i) -> Frame:
        scene, k, sample_tok = self.items[int(i)]
        lid = self.keyframes.get((sample_tok, "LIDAR_TOP"))
        if lid is None:
            raise ReaderError(f"{self.tdir}/sample_data.json: sample {sample_tok} has no LIDAR_TOP key frame")
        path = confined(self.files, lid["filename"], "point file")
        raw = read_float32(path, 5)
        lidar_ego = self._transform("calibrated_sensor", self._get_cs(lid))
        ep = self._get("ego_pose", lid["ego_pose_token"], f"ego pose of {lid['filename']}")
        ego_global = self._transform("ego_pose", ep)
        labels = instances = None
        if self.seg:
            table = "panoptic" if self.panoptic else "lidarseg"
            if lid["token"] not in self.seg:
                raise ReaderError(f"{self.tdir}/{table}.json: no labels for {lid['filename']}")
            lpath = confined(self.files, self.seg[lid["token"]], "label file")
            if self.panoptic:
                labels, instances = read_panoptic(lpath, len(raw))
            else:
                labels = apply_lut(LUT, read_labels(lpath, np.uint8, len(raw)), lpath)
        cams = []
        for ch in CAMERAS if self.with_cameras else ():
            sd = self.keyframes.get((sample_tok, ch))
            if sd is None:
                raise ReaderError(f"{self.tdir}/sample_data.json: sample {sample_tok} has no {ch} key frame")
            cs = self._get_cs(sd)
            K = np.asarray(cs.get("camera_intrinsic") or [], np.float64)
            if K.shape != (3, 3) or not np.isfinite(K).all():
                raise ReaderError(f"{self.tdir}/calibrated_sensor.json: {cs['token']} ({ch}) has no 3x3 "
                                  f"camera_intrinsic")
            epc = self._get("ego_pose", sd["ego_pose_token"], f"ego pose of {sd['filename']}")
            T = (np.linalg.inv(self._transform("calibrated_sensor", cs))
                 @ np.linalg.inv(self._transform("ego_pose", epc)) @ ego_global @ lidar_ego)
            hw = (int(sd["height"]), int(sd["width"])) if sd.get("height") and sd.get("width") else None
            img = read_image(confined(self.root, sd["filename"], "image"), hw)
            cams.append(Camera(ch, img, K, T))
        boxes = None if self.ann_of is None else self._boxes(sample_tok, ego_global @ lidar_ego)
        points, feats, names = raw[:, :3], raw[:, 3:5], ("intensity", "ring")
        if self.sweeps > 1:
            points, feats, labels, instances = self._multisweep(lid, raw, ego_global @ lidar_ego, labels, instances)
            names += ("time_lag",)
        frame = Frame(points=points, features=feats, cameras=cams, pose=ego_global @ lidar_ego,
                      timestamp=lid["timestamp"] / 1e6, source="nuscenes", labels=labels, instances=instances,
                      sequence=scene, index=k, feature_names=names, boxes=boxes)
        return check_frame(frame, path, num_classes=len(CLASS_NAMES))

    def _multisweep(self, lid, raw, lidar_global, labels, instances):
        """The devkit's from_file_multisweep: the key frame, then up to sweeps - 1 earlier sweeps
        (its prev chain), each without the points within 1 m of its sensor in x and in y, moved
        sensor -> ego -> global -> the key frame's ego -> its sensor; time_lag = the key frame's
        time minus the sweep's, in seconds. The key frame's labels stay on its points; the
        sweeps' points are unlabelled (0) and carry no instance."""
        to_ref = np.linalg.inv(lidar_global)
        pts, feats, labs, insts = [], [], [], []
        sd, seen = lid, set()
        for n in range(self.sweeps):
            if n:
                path = confined(self.files, sd["filename"], "sweep point file")
                raw = read_float32(path, 5)
            keep = ~((np.abs(raw[:, 0]) < 1.0) & (np.abs(raw[:, 1]) < 1.0))
            ep = self._get("ego_pose", sd["ego_pose_token"], f"ego pose of {sd['filename']}")
            T = to_ref @ self._transform("ego_pose", ep) @ self._transform("calibrated_sensor", self._get_cs(sd))
            p = raw[keep, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
            lag = (lid["timestamp"] - sd["timestamp"]) / 1e6
            pts.append(p.astype(np.float32))
            feats.append(np.c_[raw[keep, 3:5], np.full(int(keep.sum()), lag)].astype(np.float32))
            m = int(keep.sum())
            labs.append(labels[keep] if (n == 0 and labels is not None) else np.zeros(m, np.int64))
            insts.append(instances[keep] if (n == 0 and instances is not None) else np.zeros(m, np.int32))
            seen.add(sd["token"])
            if not sd.get("prev") or sd["prev"] in seen:
                break
            sd = self._get("sample_data", sd["prev"], f"sweep before {sd['filename']}")
        out_l = np.concatenate(labs) if labels is not None else None
        out_i = np.concatenate(insts) if instances is not None else None
        return np.concatenate(pts), np.concatenate(feats), out_l, out_i

    def _attribute(self, a, where) -> str:
        """The annotation's attribute name, "" for none; more than one is refused (the devkit's
        detection evaluation does the same)."""
        toks = a.get("attribute_tokens") or []
        if not isinstance(toks, list) or len(toks) > 1:
            raise ReaderError(f"{where}: annotation {a['token']} has attribute_tokens {toks!r} (at most one)")
        return self._get("attribute", toks[0], f"attribute of annotation {a['token']}")["name"] if toks else ""

    def _boxes(self, sample_tok, lidar_global) -> Boxes:
        """The sample's annotations of the 10 detection classes with LiDAR points, in the LiDAR
        frame: global -> ego -> LiDAR is the inverse of the LiDAR frame's pose (lidar -> ego ->
        global), so the devkit's four box moves are one matrix here. Yaw is the heading of the
        box's length axis (its x), velocity the devkit's box_velocity rotated into the LiDAR axes."""
        where = f"{self.tdir}/sample_annotation.json"
        to_lidar = np.linalg.inv(lidar_global)
        rows = []
        for a in self.ann_of.get(sample_tok, []):
            inst = self._get("instance", a["instance_token"], f"instance of annotation {a['token']}")
            name = self._get("category", inst["category_token"], f"category of instance {inst['token']}")["name"]
            cls = DETECTION_CLASS.get(name)
            if cls is None or int(a["num_lidar_pts"]) == 0:
                continue
            size = np.asarray(a["size"], np.float64)
            if size.shape != (3,) or not np.isfinite(size).all() or (size <= 0).any():
                raise ReaderError(f"{where}: annotation {a['token']} has size {a['size']} (w, l, h must be 3 "
                                  "finite values > 0)")
            T = to_lidar @ self._transform("sample_annotation", a)
            v = to_lidar[:3, :3] @ self._velocity(a)
            rows.append((T[:3, 3], size, np.arctan2(T[1, 0], T[0, 0]), v[:2], cls, self.instance_id[inst["token"]],
                         self._attribute(a, where)))
        if not rows:
            return Boxes(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2)), np.zeros(0), np.zeros(0))
        return Boxes(*(np.array(x) for x in zip(*rows)))

    def _velocity(self, a) -> np.ndarray:
        """(3,) m/s in the global frame, the devkit's box_velocity: the centre's displacement
        between the previous and next annotation of the instance (or this one where a neighbour
        is missing) over their samples' time; NaN with no neighbour or a gap over the limit."""
        prev, nxt = a.get("prev") or "", a.get("next") or ""
        if not prev and not nxt:
            return np.full(3, np.nan)
        first = self._get("sample_annotation", prev, f"prev of annotation {a['token']}") if prev else a
        last = self._get("sample_annotation", nxt, f"next of annotation {a['token']}") if nxt else a
        time = lambda r: self._get("sample", r["sample_token"], f"sample of annotation {r['token']}")["timestamp"]  # noqa: E731
        dt = (time(last) - time(first)) * 1e-6
        if dt <= 0:
            raise ReaderError(f"{self.tdir}/sample_annotation.json: annotations {first['token']} -> {last['token']} "
                              f"of one instance do not advance in time ({dt:g} s)")
        if dt > MAX_VELOCITY_DT * (2 if prev and nxt else 1):
            return np.full(3, np.nan)
        return (np.asarray(last["translation"], np.float64) - np.asarray(first["translation"], np.float64)) / dt


def read_panoptic(path, count: int):
    """(classes, instance ids) of a Panoptic-nuScenes label file: an npz whose "data" holds, per
    point, raw category * 1000 + instance; checked against the scan's length, instances kept on
    the thing classes (a stuff point with an instance id is an error)."""
    try:
        with zipfile.ZipFile(regular_file(path, "panoptic label file")) as zf:  # sizes bounded before inflating
            big = [i for i in zf.infolist() if i.file_size > 8 * count + 4096]
        if big:
            raise ReaderError(f"{path}: entry {big[0].filename} inflates to {big[0].file_size} bytes, more than the "
                              f"labels of {count} points can take")
        with np.load(path, allow_pickle=False) as z:
            data = np.asarray(z["data"]).astype(np.int64).ravel()
    except zipfile.BadZipFile as e:
        raise ReaderError(f"{path}: not a panoptic label file (BadZipFile: {e})") from None
    except (OSError, ValueError, KeyError, EOFError) as e:
        if isinstance(e, ReaderError):
            raise
        raise ReaderError(f"{path}: not a panoptic label file ({type(e).__name__}: {e})") from None
    if len(data) != count:
        raise ReaderError(f"{path}: {len(data)} panoptic labels for a scan of {count} points")
    labels = apply_lut(LUT, data // 1000, path)
    inst = (data % 1000).astype(np.int32)
    bad = (inst > 0) & ~np.isin(labels, THING_CLASSES) & (labels > 0)
    if bad.any():
        raise ReaderError(f"{path}: {int(bad.sum())} points of stuff classes carry instance ids")
    return labels, np.where(np.isin(labels, THING_CLASSES), inst, 0).astype(np.int32)
