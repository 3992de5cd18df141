"""Waymo Open Dataset v2 (parquet, one file per segment and component), read with pyarrow.

    <root>/<training|validation>/<component>/<context_name>.parquet

Components: lidar (range images, top LiDAR = laser 1), lidar_calibration, vehicle_pose,
lidar_segmentation (optional: frames without it have no labels), camera_image and
camera_calibration (optional with cameras=False). Range image -> points as the official
toolkit: inclination from beam_inclination.values (or uniform between min and max), reversed so
row 0 is the top beam; azimuth (2 (W - j - 0.5) / W - 1) pi - atan2(E10, E00); the sensor-frame
point is rotated into the vehicle frame by the extrinsic E; returns with range <= 0 dropped.
The frame's "LiDAR frame" is the vehicle frame (pose = world_from_vehicle). Intensity is
tanh-squashed; elongation is the second feature. Cameras: intrinsics f_u, f_v, c_u, c_v; the
Waymo camera frame (x forward, y left, z up) is turned into OpenCV's (x right, y down, z
forward), which gives u = f_u (-y / x) + c_u as in the toolkit; lens distortion (k1, k2, p1,
p2, k3) is not applied to the points, a known approximation (< 1 px in the image centre).
Column names follow the v2 naming rule `[Component].field.subfield` of the dataset's v2
documentation (not checked here against a real file's header; a missing column is an error that
names it).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..frame import Camera, Frame
from .common import ItemSource, ReaderError

CLASS_NAMES = ("undefined", "car", "truck", "bus", "other_vehicle", "motorcyclist", "bicyclist", "pedestrian", "sign",
               "traffic_light", "pole", "construction_cone", "bicycle", "motorcycle", "building", "vegetation",
               "tree_trunk", "curb", "road", "lane_marker", "other_ground", "walkable", "sidewalk")
VEHICLE_CLASSES = (1, 2, 3, 4)
SPLIT_DIRS = {"train": "training", "val": "validation", "test": "testing"}
TOP = 1
CAMERA_NAMES = {1: "FRONT", 2: "FRONT_LEFT", 3: "FRONT_RIGHT", 4: "SIDE_LEFT", 5: "SIDE_RIGHT"}
SEG, TS, LASER, CAM = "key.segment_context_name", "key.frame_timestamp_micros", "key.laser_name", "key.camera_name"
LIDAR_RI = "[LiDARComponent].range_image_return1"
CALIB = "[LiDARCalibrationComponent]"
POSE = "[VehiclePoseComponent].world_from_vehicle.transform"
SEG_RI = "[LiDARSegmentationLabelComponent].range_image_return1"
IMAGE = "[CameraImageComponent].image"
CCAL = "[CameraCalibrationComponent]"
# OpenCV camera axes from Waymo's: x_cv = -y, y_cv = -z, z_cv = x
CV_FROM_WAYMO = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], np.float64)


def _read(path: Path, columns) -> dict:
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise ImportError("Waymo v2 needs pyarrow: pip install 'largead_jax[waymo]'") from None
    if not path.exists():
        raise ReaderError(f"{path}: missing parquet file")
    try:
        schema = pq.read_schema(path)
    except Exception as e:  # pyarrow raises several types for a damaged file
        raise ReaderError(f"{path}: unreadable parquet ({e})") from None
    missing = [c for c in columns if c not in schema.names]
    if missing:
        raise ReaderError(f"{path}: missing column(s) {missing}")
    return pq.read_table(path, columns=list(columns)).to_pydict()


def range_image_to_points(ri: np.ndarray, extrinsic: np.ndarray, inclinations: np.ndarray):
    """(points (N, 3) vehicle frame, kept (H, W) bool) of an (H, W, C) range image; channel 0 is
    range. inclinations: (H,) radians with row 0 the top beam."""
    H, W = ri.shape[:2]
    rng = ri[..., 0]
    az_corr = np.arctan2(extrinsic[1, 0], extrinsic[0, 0])
    az = (2 * ((W - np.arange(W) - 0.5) / W) - 1) * np.pi - az_corr
    inc = np.asarray(inclinations, np.float64)[:, None]
    cos_i = np.cos(inc)
    p = np.stack([rng * np.cos(az)[None] * cos_i, rng * np.sin(az)[None] * cos_i, rng * np.sin(inc) * np.ones((1, W))],
                 axis=-1)
    keep = rng > 0
    pts = p[keep] @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    return pts, keep


class WaymoSource(ItemSource):
    def __init__(self, root, split: str = "train", cameras: bool = True, labelled_only: bool = False):
        self.root, self.with_cameras = Path(root), cameras
        self.dir = self.root / SPLIT_DIRS.get(split, split)
        seg_files = sorted((self.dir / "lidar").glob("*.parquet"))
        if not seg_files:
            raise ReaderError(f"{self.dir / 'lidar'}: no segment parquet files")
        self.items, self._cache = [], {}
        for f in seg_files:
            ctx = f.stem
            t = _read(f, [TS, LASER])
            stamps = sorted({ts for ts, ln in zip(t[TS], t[LASER]) if ln == TOP})
            if labelled_only:
                stamps = sorted(set(stamps) & set(self._labels(ctx)))
            self.items += [(ctx, k, ts) for k, ts in enumerate(stamps)]

    def _file(self, component, ctx) -> Path:
        return self.dir / component / f"{ctx}.parquet"

    def _labels(self, ctx) -> dict:
        key = ("seg", ctx)
        if key not in self._cache:
            path = self._file("lidar_segmentation", ctx)
            out = {}
            if path.exists():
                t = _read(path, [TS, LASER, f"{SEG_RI}.values", f"{SEG_RI}.shape"])
                for ts, ln, v, s in zip(t[TS], t[LASER], t[f"{SEG_RI}.values"], t[f"{SEG_RI}.shape"]):
                    if ln == TOP:
                        out[ts] = (np.asarray(v, np.int64), tuple(s), path)
            self._cache[key] = out
        return self._cache[key]

    def _segment(self, ctx) -> dict:
        """Calibration, poses and camera calibration of one segment (read once)."""
        if ctx in self._cache:
            return self._cache[ctx]
        cpath = self._file("lidar_calibration", ctx)
        cal = _read(cpath, [LASER, f"{CALIB}.extrinsic.transform", f"{CALIB}.beam_inclination.values",
                            f"{CALIB}.beam_inclination.min", f"{CALIB}.beam_inclination.max"])
        rec = None
        for i, ln in enumerate(cal[LASER]):
            if ln == TOP:
                rec = {k: cal[k][i] for k in cal}
        if rec is None:
            raise ReaderError(f"{cpath}: no calibration record for the top LiDAR (laser {TOP})")
        E = np.asarray(rec[f"{CALIB}.extrinsic.transform"], np.float64).reshape(4, 4)
        ppath = self._file("vehicle_pose", ctx)
        pt = _read(ppath, [TS, POSE])
        poses = {ts: np.asarray(m, np.float64).reshape(4, 4) for ts, m in zip(pt[TS], pt[POSE])}
        cams = {}
        if self.with_cameras:
            ccpath = self._file("camera_calibration", ctx)
            names = [f"{CCAL}.intrinsic.{k}" for k in ("f_u", "f_v", "c_u", "c_v")]
            cc = _read(ccpath, [CAM, f"{CCAL}.extrinsic.transform", f"{CCAL}.width", f"{CCAL}.height", *names])
            for i, cn in enumerate(cc[CAM]):
                fu, fv, cu, cv = (cc[n][i] for n in names)
                K = np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1]], np.float64)
                Ec = np.asarray(cc[f"{CCAL}.extrinsic.transform"][i], np.float64).reshape(4, 4)  # camera -> vehicle
                cams[cn] = (K, CV_FROM_WAYMO @ np.linalg.inv(Ec), (cc[f"{CCAL}.height"][i], cc[f"{CCAL}.width"][i]))
        self._cache[ctx] = {"E": E, "inc": rec, "poses": poses, "cams": cams, "calib_path": cpath, "pose_path": ppath}
        return self._cache[ctx]

    def __getitem__(self, i) -> Frame:
        ctx, k, ts = self.items[int(i)]
        seg = self._segment(ctx)
        lpath = self._file("lidar", ctx)
        t = _read(lpath, [TS, LASER, f"{LIDAR_RI}.values", f"{LIDAR_RI}.shape"])
        row = [j for j, (a, b) in enumerate(zip(t[TS], t[LASER])) if a == ts and b == TOP]
        if not row:
            raise ReaderError(f"{lpath}: no top-LiDAR range image at {ts}")
        shape = tuple(t[f"{LIDAR_RI}.shape"][row[0]])
        vals = np.asarray(t[f"{LIDAR_RI}.values"][row[0]], np.float32)
        if len(shape) != 3 or vals.size != int(np.prod(shape)):
            raise ReaderError(f"{lpath}: range image at {ts} has {vals.size} values for shape {shape}")
        ri = vals.reshape(shape)
        if not np.isfinite(ri).all():
            raise ReaderError(f"{lpath}: range image at {ts} has NaN or infinite values")
        H = shape[0]
        inc = seg["inc"]
        values = inc[f"{CALIB}.beam_inclination.values"]
        if values:
            if len(values) != H:
                raise ReaderError(f"{seg['calib_path']}: {len(values)} beam inclinations for a range image of {H} rows")
            incl = np.asarray(values, np.float64)[::-1]
        else:
            incl = np.linspace(inc[f"{CALIB}.beam_inclination.min"], inc[f"{CALIB}.beam_inclination.max"], H)[::-1]
        pts, keep = range_image_to_points(ri, seg["E"], incl)
        feats = np.stack([np.tanh(ri[..., 1][keep]), ri[..., 2][keep]], axis=1)
        labels = instances = None
        lab = self._labels(ctx).get(ts)
        if lab is not None:
            v, s, path = lab
            if s[:2] != shape[:2] or v.size != int(np.prod(s)):
                raise ReaderError(f"{path}: label image {s} does not match the range image {shape} at {ts}")
            li = v.reshape(s)
            instances, labels = li[..., 0][keep].astype(np.int32), li[..., 1][keep].astype(np.int32)
        if ts not in seg["poses"]:
            raise ReaderError(f"{seg['pose_path']}: no vehicle pose at {ts}")
        cams = self._cameras(ctx, ts, seg) if self.with_cameras else []
        return Frame(points=pts.astype(np.float32), features=feats.astype(np.float32), cameras=cams,
                     pose=seg["poses"][ts], timestamp=ts / 1e6, source="waymo", labels=labels, instances=instances,
                     sequence=ctx, index=k, feature_names=("intensity", "elongation"))

    def _cameras(self, ctx, ts, seg):
        path = self._file("camera_image", ctx)
        t = _read(path, [TS, CAM, IMAGE])
        out = []
        for a, cn, img in zip(t[TS], t[CAM], t[IMAGE]):
            if a != ts:
                continue
            if cn not in seg["cams"]:
                raise ReaderError(f"{self._file('camera_calibration', ctx)}: no calibration for camera {cn}")
            dec = cv2.imdecode(np.frombuffer(img or b"", np.uint8), cv2.IMREAD_COLOR)
            if dec is None:
                raise ReaderError(f"{path}: undecodable image of camera {cn} at {ts}")
            K, T, _ = seg["cams"][cn]
            out.append(Camera(CAMERA_NAMES.get(cn, str(cn)), cv2.cvtColor(dec, cv2.COLOR_BGR2RGB), K, T))
        return sorted(out, key=lambda c: list(CAMERA_NAMES.values()).index(c.name) if c.name in CAMERA_NAMES.values() else 99)
