"""Waymo Open Dataset v2 (parquet, one file per segment and component), read with pyarrow.

    <root>/<training|validation>/<component>/<context_name>.parquet

Components: lidar (range images, top LiDAR = laser 1), lidar_calibration, vehicle_pose,
lidar_segmentation (optional: frames without it have no labels), camera_image and
camera_calibration (optional with cameras=False). Range image -> points as the official
toolkit: inclination from beam_inclination.values (or, without them, the bin centres
min + (i + 0.5) / H * (max - min) of the toolkit's compute_inclination), reversed so row 0 is
the top beam; azimuth (2 (W - j - 0.5) / W - 1) pi - atan2(E10, E00); the sensor-frame
point is rotated into the vehicle frame by the extrinsic E; returns with range <= 0 dropped.
The frame's "LiDAR frame" is the vehicle frame (pose = world_from_vehicle). Intensity is
tanh-squashed; elongation is the second feature. Cameras: intrinsics f_u, f_v, c_u, c_v; the
Waymo camera frame (x forward, y left, z up) is turned into OpenCV's (x right, y down, z
forward), which gives u = f_u (-y / x) + c_u as in the toolkit; lens distortion (k1, k2, p1,
p2, k3) is not applied to the points, a known approximation (< 1 px in the image centre).
The TOP LiDAR's per-pixel vehicle pose (the range-image pose component) is not applied: the
ego motion during the sweep (about 1 m at 10 m/s over its 0.1 s) stays in the points, as in the
v2 component's plain conversion; every point is in the frame's vehicle pose at its timestamp.
A segment is read once per component: an index of (timestamp, sensor) -> (row group, row) from
the key columns, then one row group per frame, so memory does not grow with the segment.
Column names follow the v2 naming rule `[Component].field.subfield` of the dataset's v2
documentation (not checked here against a real file's header; a missing column is an error that
names it).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..frame import Camera, Frame
from ...common.files import MAX_TABLE_BYTES
from .common import ItemSource, ReaderError, check_frame, decode_image, regular_file, rigid_problem

CLASS_NAMES = ("undefined", "car", "truck", "bus", "other_vehicle", "motorcyclist", "bicyclist", "pedestrian", "sign",
               "traffic_light", "pole", "construction_cone", "bicycle", "motorcycle", "building", "vegetation",
               "tree_trunk", "curb", "road", "lane_marker", "other_ground", "walkable", "sidewalk")
VEHICLE_CLASSES = (1, 2, 3, 4)
THING_CLASSES = (1, 2, 3, 4, 5, 6, 7, 12, 13)  # vehicles, cyclists, pedestrians, bicycles, motorcycles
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
MAX_ROW_GROUP_BYTES = 4 << 30  # one row group of a component (Waymo's are tens of frames, well under 1 GiB)
COMPONENTS = ("lidar", "lidar_segmentation", "lidar_calibration", "vehicle_pose", "camera_image", "camera_calibration")
# OpenCV camera axes from Waymo's: x_cv = -y, y_cv = -z, z_cv = x
CV_FROM_WAYMO = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], np.float64)


def _pq():
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise ImportError("Waymo v2 needs pyarrow: pip install 'largead_jax[waymo]'") from None
    return pq


def _open(path: Path, columns):
    """A parquet file checked to have `columns` (its schema is read, nothing else)."""
    pq = _pq()
    regular_file(path, "parquet file", MAX_TABLE_BYTES)
    try:
        pf = pq.ParquetFile(path)
    except Exception as e:  # pyarrow raises several types for a damaged file
        raise ReaderError(f"{path}: unreadable parquet ({e})") from None
    missing = [c for c in columns if c not in pf.schema_arrow.names]
    if missing:
        raise ReaderError(f"{path}: missing column(s) {missing}")
    return pf


def _read(path: Path, columns) -> dict:
    """Whole columns of a small table (calibration, poses) as Python lists."""
    return _open(path, columns).read(columns=list(columns)).to_pydict()


class _Rows:
    """Per-frame access to a large component (range images, camera images) of one segment: an
    index (timestamp, sensor) -> (row group, row) built from the key columns alone, then one row
    group read per frame, so memory follows the row groups, not the segment's length."""

    def __init__(self, path: Path, sensor_col: str, value_cols):
        self.path, self.cols = path, list(value_cols)
        self.pf = _open(path, [TS, sensor_col, *self.cols])
        self.index = {}
        for rg in range(self.pf.num_row_groups):
            keys = self.pf.read_row_group(rg, columns=[TS, sensor_col]).to_pydict()
            for row, key in enumerate(zip(keys[TS], keys[sensor_col])):
                if key in self.index:
                    raise ReaderError(f"{path}: two rows for timestamp {key[0]} and sensor {key[1]} (two frames "
                                      "with one timestamp)")
                self.index[key] = (rg, row)

    def _check_size(self, rg: int) -> None:
        """The uncompressed bytes the file's metadata claims for the columns read, bounded before
        pyarrow allocates them (a hostile file may claim any size)."""
        meta = self.pf.metadata.row_group(rg)
        names = {meta.column(j).path_in_schema: j for j in range(meta.num_columns)}
        want = [j for n, j in names.items() if any(n == c or n.startswith(c + ".") for c in self.cols)]
        size = sum(meta.column(j).total_uncompressed_size for j in want)
        if size > MAX_ROW_GROUP_BYTES:
            raise ReaderError(f"{self.path}: row group {rg} claims {size} uncompressed bytes for {self.cols} (at most "
                              f"{MAX_ROW_GROUP_BYTES})")

    def get(self, ts, sensor):
        """The value columns of one row as pyarrow scalars, or None when absent."""
        if (ts, sensor) not in self.index:
            return None
        rg, row = self.index[(ts, sensor)]
        self._check_size(rg)
        t = self.pf.read_row_group(rg, columns=self.cols).slice(row, 1)
        return {c: t.column(c)[0] for c in self.cols}


def _array(scalar, dtype) -> np.ndarray:
    """A list cell of a parquet row as a numpy array (no Python list in between)."""
    if not scalar.is_valid:
        return np.zeros(0, dtype)
    return np.asarray(scalar.values.to_numpy(zero_copy_only=False), dtype)


def bin_centre_inclinations(lo: float, hi: float, rows: int) -> np.ndarray:
    """Beam inclinations of a range image without per-beam values, as the toolkit's
    compute_inclination: bin centres lo + (i + 0.5) / H * (hi - lo), ascending (row H-1 first)."""
    return lo + (np.arange(rows) + 0.5) / rows * (hi - lo)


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
            stamps = sorted(ts for ts, ln in self._rows("lidar", ctx).index if ln == TOP)
            if labelled_only:
                labels = self._rows("lidar_segmentation", ctx)
                stamps = [ts for ts in stamps if labels is not None and (ts, TOP) in labels.index]
            self.items += [(ctx, k, ts) for k, ts in enumerate(stamps)]

    def _file(self, component, ctx) -> Path:
        return self.dir / component / f"{ctx}.parquet"

    def inputs(self, i) -> list[Path]:
        """Every component file of the frame's segment (a frame is a row of each)."""
        ctx = self.items[int(i)][0]
        return [self._file(c, ctx) for c in COMPONENTS]

    def _rows(self, component, ctx) -> _Rows | None:
        """The per-frame reader of one component of a segment (built once; None when the
        optional labels file is absent)."""
        key = (component, ctx)
        if key not in self._cache:
            path = self._file(component, ctx)
            if component == "lidar":
                r = _Rows(path, LASER, [f"{LIDAR_RI}.values", f"{LIDAR_RI}.shape"])
            elif component == "lidar_segmentation":
                r = _Rows(path, LASER, [f"{SEG_RI}.values", f"{SEG_RI}.shape"]) if path.exists() else None
            else:
                r = _Rows(path, CAM, [IMAGE])
            self._cache[key] = r
        return self._cache[key]

    def _segment(self, ctx) -> dict:
        """Calibration, poses and camera calibration of one segment (read once; small tables)."""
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
        why = rigid_problem(E)
        if why:
            raise ReaderError(f"{cpath}: the top LiDAR's extrinsic is not rigid ({why})")
        lo, hi = rec[f"{CALIB}.beam_inclination.min"], rec[f"{CALIB}.beam_inclination.max"]
        if not rec[f"{CALIB}.beam_inclination.values"] and not (np.isfinite([lo, hi]).all() and lo < hi):
            raise ReaderError(f"{cpath}: beam_inclination min {lo} must be below max {hi}")
        ppath = self._file("vehicle_pose", ctx)
        pt = _read(ppath, [TS, POSE])
        poses = {}
        for ts, m in zip(pt[TS], pt[POSE]):
            if ts in poses:
                raise ReaderError(f"{ppath}: two vehicle poses at timestamp {ts}")
            poses[ts] = np.asarray(m, np.float64).reshape(4, 4)
        cams = {}
        if self.with_cameras:
            ccpath = self._file("camera_calibration", ctx)
            names = [f"{CCAL}.intrinsic.{k}" for k in ("f_u", "f_v", "c_u", "c_v")]
            cc = _read(ccpath, [CAM, f"{CCAL}.extrinsic.transform", f"{CCAL}.width", f"{CCAL}.height", *names])
            for i, cn in enumerate(cc[CAM]):
                fu, fv, cu, cv = (cc[n][i] for n in names)
                K = np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1]], np.float64)
                Ec = np.asarray(cc[f"{CCAL}.extrinsic.transform"][i], np.float64).reshape(4, 4)  # camera -> vehicle
                if rigid_problem(Ec):
                    raise ReaderError(f"{ccpath}: camera {cn}'s extrinsic is not rigid ({rigid_problem(Ec)})")
                cams[cn] = (K, CV_FROM_WAYMO @ np.linalg.inv(Ec), (cc[f"{CCAL}.height"][i], cc[f"{CCAL}.width"][i]))
        self._cache[ctx] = {"E": E, "inc": rec, "poses": poses, "cams": cams, "calib_path": cpath, "pose_path": ppath}
        return self._cache[ctx]

    def describe(self, i) -> str:
        ctx, k, ts = self.items[int(i)]
        return f"{self._file('lidar', ctx)}: frame {k} (timestamp {ts})"

    def __getitem__(self, i) -> Frame:
        ctx, k, ts = self.items[int(i)]
        seg = self._segment(ctx)
        lpath = self._file("lidar", ctx)
        row = self._rows("lidar", ctx).get(ts, TOP)
        if row is None:
            raise ReaderError(f"{lpath}: no top-LiDAR range image at {ts}")
        shape = tuple(int(v) for v in _array(row[f"{LIDAR_RI}.shape"], np.int64))
        # sizes in Python's exact integers: np.prod of int64 wraps, and a wrapped size passes a bound
        if len(shape) != 3 or min(shape) <= 0 or math.prod(shape) > 50_000_000:
            raise ReaderError(f"{lpath}: range image at {ts} has shape {shape}")
        vals = _array(row[f"{LIDAR_RI}.values"], np.float32)
        if vals.size != math.prod(shape):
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
            incl = bin_centre_inclinations(inc[f"{CALIB}.beam_inclination.min"],
                                           inc[f"{CALIB}.beam_inclination.max"], H)[::-1]
        pts, keep = range_image_to_points(ri, seg["E"], incl)
        feats = np.stack([np.tanh(ri[..., 1][keep]), ri[..., 2][keep]], axis=1)
        labels = instances = None
        lrows = self._rows("lidar_segmentation", ctx)
        lab = lrows.get(ts, TOP) if lrows is not None else None
        if lab is not None:
            path = self._file("lidar_segmentation", ctx)
            s = tuple(int(v) for v in _array(lab[f"{SEG_RI}.shape"], np.int64))
            v = _array(lab[f"{SEG_RI}.values"], np.int64)
            if s[:2] != shape[:2] or len(s) != 3 or v.size != math.prod(s):
                raise ReaderError(f"{path}: label image {s} does not match the range image {shape} at {ts}")
            li = v.reshape(s)
            instances, labels = li[..., 0][keep].astype(np.int32), li[..., 1][keep].astype(np.int32)
        if ts not in seg["poses"]:
            raise ReaderError(f"{seg['pose_path']}: no vehicle pose at {ts}")
        cams = self._cameras(ctx, ts, seg) if self.with_cameras else []
        frame = Frame(points=pts.astype(np.float32), features=feats.astype(np.float32), cameras=cams,
                      pose=seg["poses"][ts], timestamp=ts / 1e6, source="waymo", labels=labels, instances=instances,
                      sequence=ctx, index=k, feature_names=("intensity", "elongation"))
        return check_frame(frame, f"{lpath} (timestamp {ts})", num_classes=len(CLASS_NAMES))

    def _cameras(self, ctx, ts, seg):
        path = self._file("camera_image", ctx)
        rows = self._rows("camera_image", ctx)
        out = []
        for cn in sorted(cn for t, cn in rows.index if t == ts):
            if cn not in seg["cams"]:
                raise ReaderError(f"{self._file('camera_calibration', ctx)}: no calibration for camera {cn}")
            K, T, hw = seg["cams"][cn]
            img = rows.get(ts, cn)[IMAGE]
            data = img.as_py() if img.is_valid else b""
            out.append(Camera(CAMERA_NAMES.get(cn, str(cn)),
                              decode_image(data or b"", f"{path}: camera {cn} at {ts}", hw), K, T))
        order = list(CAMERA_NAMES.values())
        return sorted(out, key=lambda c: order.index(c.name) if c.name in order else 99)
