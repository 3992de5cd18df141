"""SemanticKITTI and the datasets in its layout (ScribbleKITTI, SemanticPOSS, SemanticSTF,
SynLiDAR, RELLIS-3D): `sequences/XX/velodyne/NNNNNN.bin` (float32 x, y, z, remission),
`labels/NNNNNN.label` (uint32: semantic = & 0xFFFF, instance = >> 16), `calib.txt` (P2, Tr),
`poses.txt` (camera-0 poses; LiDAR pose = inv(Tr) P Tr) and `image_2/NNNNNN.png`.

Classes come from a label-map file in semantic-kitti-api's YAML layout (`learning_map`, and
optionally `labels` + `learning_map_inv` for names and `split` for sequences); without one the
SemanticKITTI map and split of semantic-kitti-api's semantic-kitti.yaml are used. A dataset without images (no image_2
folder) yields frames without cameras; a missing image inside an existing image_2 is an error.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..frame import Camera, Frame
from .common import (MAX_TEXT_BYTES, ItemSource, ReaderError, apply_lut, check_frame, lookup_table, read_float32,
                     read_image, read_labels, regular_file, rigid_problem)

CLASS_NAMES = ("ignore", "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist",
               "motorcyclist", "road", "parking", "sidewalk", "other-ground", "building", "fence", "vegetation",
               "trunk", "terrain", "pole", "traffic-sign")
LEARNING_MAP = {0: 0, 1: 0, 10: 1, 11: 2, 13: 5, 15: 3, 16: 5, 18: 4, 20: 5, 30: 6, 31: 7, 32: 8, 40: 9, 44: 10,
                48: 11, 49: 12, 50: 13, 51: 14, 52: 0, 60: 9, 70: 15, 71: 16, 72: 17, 80: 18, 81: 19, 99: 0,
                252: 1, 253: 7, 254: 6, 255: 8, 256: 5, 257: 5, 258: 4, 259: 5}
SPLITS = {"train": [0, 1, 2, 3, 4, 5, 6, 7, 9, 10], "val": [8], "test": list(range(11, 22))}
VEHICLE_CLASSES = (1, 2, 3, 4, 5)   # car, bicycle, motorcycle, truck, other-vehicle
# semantic-kitti-api's panoptic things: the movable object classes
THING_NAMES = ("car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist", "motorcyclist")


def load_label_map(path) -> dict:
    """{"learning_map": {raw: class}, "names": [...], "split": {...}} from a YAML / JSON file."""
    path = regular_file(path, "label-map file", MAX_TEXT_BYTES)
    text = path.read_text(errors="replace")
    try:
        if path.suffix == ".json":
            data = json.loads(text)
        else:
            import yaml  # PyYAML comes with flax

            data = yaml.safe_load(text)
    except (ValueError, RecursionError) as e:  # JSONDecodeError is a ValueError
        raise ReaderError(f"{path}: unparsable label map ({type(e).__name__})") from None
    except Exception as e:  # yaml.YAMLError and its kin
        if type(e).__module__.startswith("yaml"):
            raise ReaderError(f"{path}: unparsable label map ({e})") from None
        raise
    if not isinstance(data, dict) or "learning_map" not in data:
        raise ReaderError(f"{path}: a label map needs a 'learning_map' (raw id -> class)")
    lm = _id_map(path, data["learning_map"], "learning_map")
    names = None
    if "labels" in data and "learning_map_inv" in data:
        inv = _id_map(path, data["learning_map_inv"], "learning_map_inv")
        names = [data["labels"].get(inv[c], data["labels"].get(str(inv[c]), str(c))) for c in sorted(inv)]
    split = data.get("split")
    if split is not None:
        split = {("val" if k == "valid" else k): [int(s) for s in v] for k, v in split.items()}
    return {"learning_map": lm, "names": names, "split": split}


MAX_RAW_ID = 0xFFFF  # SemanticKITTI's label is the lower 16 bits of each uint32 (the upper: instance)


def _id_map(path, m, key: str) -> dict:
    """{raw id: class} with both sides integers in 0..MAX_RAW_ID: a key -1 would index the lookup
    table's last row, and a key of 4e9 would allocate a 16 GiB table."""
    if not isinstance(m, dict) or not m:
        raise ReaderError(f"{path}: '{key}' must be a non-empty mapping of raw id -> class")
    out = {}
    for k, v in m.items():
        try:
            k2, v2 = int(k), int(v)
        except (TypeError, ValueError):
            raise ReaderError(f"{path}: '{key}' entry {k!r}: {v!r} is not integer -> integer") from None
        if isinstance(k, float) or isinstance(v, (bool, float)) or not (0 <= k2 <= MAX_RAW_ID and 0 <= v2 <= MAX_RAW_ID):
            raise ReaderError(f"{path}: '{key}' entry {k!r}: {v!r} is outside 0..{MAX_RAW_ID} (raw ids and classes "
                              "are 16-bit, non-negative integers)")
        out[k2] = v2
    return out


def parse_calib(path) -> dict:
    """{"P2": (3, 4), "Tr": (4, 4)} from a KITTI calib.txt."""
    lines = regular_file(path, "calibration file", MAX_TEXT_BYTES).read_text(errors="replace").splitlines()
    rec = {}
    for ln in lines:
        if ":" in ln:
            k, v = ln.split(":", 1)
            try:
                rec[k.strip()] = np.array([float(x) for x in v.split()])
            except ValueError:
                raise ReaderError(f"{path}: unparsable line {ln!r}") from None
    for k in ("P2", "Tr"):
        if k not in rec or rec[k].size != 12:
            raise ReaderError(f"{path}: missing or malformed {k} (12 floats expected)")
    Tr = np.eye(4)
    Tr[:3] = rec["Tr"].reshape(3, 4)
    why = rigid_problem(Tr)
    if why or not np.isfinite(rec["P2"]).all():
        raise ReaderError(f"{path}: Tr is not rigid ({why})" if why else f"{path}: P2 has NaN or infinite entries")
    return {"P2": rec["P2"].reshape(3, 4), "Tr": Tr}


def scan_number(path: Path) -> int:
    """The scan's number, from its name (NNNNNN.bin): poses, timestamps, labels, images and VFM
    masks are matched to a scan by it, never by its position among the files."""
    if not path.stem.isdigit():
        raise ReaderError(f"{path}: a scan's name must be its number (NNNNNN.bin)")
    return int(path.stem)


def parse_times(path, count: int, last_scan) -> np.ndarray:
    """Seconds of each scan (times.txt, one per line); without the file, 0.1 s per scan number
    (the 10 Hz of the sensor)."""
    path = Path(path)
    if not path.exists():
        return 0.1 * np.arange(count, dtype=np.float64)
    try:
        vals = np.loadtxt(regular_file(path, "timestamps", MAX_TEXT_BYTES), ndmin=1)
    except ValueError as e:
        raise ReaderError(f"{path}: unparsable timestamps ({e})") from None
    if vals.ndim != 1 or len(vals) < count or not np.isfinite(vals[:count]).all():
        raise ReaderError(f"{last_scan}: no finite timestamp in {path} (it has {len(vals)} lines; scan "
                          f"{count - 1} needs line {count})")
    return vals


def parse_poses(path, count: int, last_scan=None) -> np.ndarray:
    """The poses of scans 0..count-1 (poses.txt, 12 values per line, line k = scan k)."""
    path = regular_file(path, "poses file", MAX_TEXT_BYTES)
    try:
        vals = np.loadtxt(path, ndmin=2)
    except ValueError as e:
        raise ReaderError(f"{path}: unparsable poses ({e})") from None
    if vals.shape[1] != 12:
        raise ReaderError(f"{path}: poses of {vals.shape[1]} values (12 per scan)")
    if len(vals) < count:
        raise ReaderError(f"{last_scan or path}: no pose in {path} (it has {len(vals)} lines; scan {count - 1} "
                          f"needs line {count})")
    P = np.tile(np.eye(4), (len(vals), 1, 1))
    P[:, :3] = vals.reshape(-1, 3, 4)
    for k, T in enumerate(P[:count]):
        why = rigid_problem(T)
        if why:
            raise ReaderError(f"{path}: pose of scan {k} (line {k + 1}) is not rigid: {why}")
    return P


def camera_from_p2(P2: np.ndarray, Tr: np.ndarray, path=""):
    """(K, T_cam_lidar) of image_2: P2 = K [I | t], so T = [I | t] Tr (rectified camera 2)."""
    K = P2[:, :3].copy()
    shift = np.eye(4)
    try:
        shift[:3, 3] = np.linalg.solve(K, P2[:, 3])
    except np.linalg.LinAlgError:
        raise ReaderError(f"{path}: P2's intrinsics {K.tolist()} are singular (no point projects)") from None
    return K, shift @ Tr


class KittiFormatSource(ItemSource):
    def __init__(self, root, split: str = "train", label_map=None, sequences=None, cameras: bool = True,
                 name: str = "semantickitti"):
        self.root, self.name, self.with_cameras = Path(root), name, cameras
        self.label_map = Path(label_map) if label_map else None
        lm = load_label_map(label_map) if label_map else {"learning_map": LEARNING_MAP, "names": CLASS_NAMES,
                                                          "split": SPLITS}
        self.lut = lookup_table(lm["learning_map"])
        self.class_names = tuple(lm["names"] or CLASS_NAMES)
        if sequences is None:
            splits = lm["split"] or SPLITS
            if split not in splits:
                raise ReaderError(f"{label_map or 'SemanticKITTI'}: no split {split!r} (has {sorted(splits)})")
            sequences = splits[split]
        self.items, self._seq = [], {}
        for s in sequences:
            seq = f"{int(s):02d}" if str(s).isdigit() else str(s)
            d = self.root / "sequences" / seq
            if not (d / "velodyne").is_dir():
                raise ReaderError(f"{d / 'velodyne'}: missing scan folder of sequence {seq}")
            self.items += [(seq, scan_number(p), p) for p in sorted((d / "velodyne").glob("*.bin"))]
        if not self.items:
            raise ReaderError(f"{self.root}/sequences: no scans in sequences {list(sequences)}")

    def _sequence(self, seq):
        """(calib, LiDAR poses, timestamps) of a sequence, both indexed by scan number (line k of
        poses.txt / times.txt belongs to scan k, so a missing scan shifts nothing)."""
        if seq not in self._seq:
            d = self.root / "sequences" / seq
            calib = parse_calib(d / "calib.txt")
            last = max((it for it in self.items if it[0] == seq), key=lambda it: it[1])
            poses = parse_poses(d / "poses.txt", last[1] + 1, last[2])
            times = parse_times(d / "times.txt", last[1] + 1, last[2])
            Tr, Tr_inv = calib["Tr"], np.linalg.inv(calib["Tr"])
            self._seq[seq] = (calib, np.einsum("ij,njk,kl->nil", Tr_inv, poses, Tr), times)
        return self._seq[seq]

    def describe(self, i) -> str:
        return str(self.items[int(i)][2])

    def inputs(self, i) -> list[Path]:
        path = self.items[int(i)][2]
        d = path.parent.parent
        out = [path, d / "labels" / f"{path.stem}.label", d / "calib.txt", d / "poses.txt", d / "times.txt"]
        out += [d / "image_2" / f"{path.stem}.png"] if self.with_cameras else []
        return out + ([self.label_map] if self.label_map else [])

    def __getitem__(self, i) -> Frame:
        seq, k, path = self.items[int(i)]
        raw = read_float32(path, 4)
        calib, poses, times = self._sequence(seq)
        d = self.root / "sequences" / seq
        labels = instances = None
        lpath = d / "labels" / f"{path.stem}.label"
        if (d / "labels").is_dir():
            lab = read_labels(lpath, np.uint32, len(raw))
            labels = apply_lut(self.lut, lab & 0xFFFF, lpath)
            things = [i for i, n in enumerate(self.class_names) if n in THING_NAMES]
            # instance ids (upper 16 bits) on the thing classes only: stuff carries 0, as panoptic scoring expects
            instances = np.where(np.isin(labels, things), lab >> 16, 0).astype(np.int32)
        cams = []
        if self.with_cameras and (d / "image_2").is_dir():
            K, T = camera_from_p2(calib["P2"], calib["Tr"], d / "calib.txt")
            cams.append(Camera("image_2", read_image(d / "image_2" / f"{path.stem}.png"), K, T))
        frame = Frame(points=raw[:, :3], features=raw[:, 3:4], cameras=cams, pose=poses[k], timestamp=float(times[k]),
                      source=self.name, labels=labels, instances=instances, sequence=seq, index=k,
                      feature_names=("intensity",))
        return check_frame(frame, path, num_classes=len(self.class_names))
