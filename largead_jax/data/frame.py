"""The frame contract: what every data source yields.

A `Frame` is one LiDAR sweep with the synchronised camera images that see it. All sources
(the embedded procedural scenes and the real-dataset readers) produce exactly this, so the
preprocessing, the loader and the models never look at a dataset's own layout.
"""
from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np


@dataclasses.dataclass
class Camera:
    """One calibrated camera image.

    name: channel name, e.g. "CAM_FRONT".
    image: (H, W, 3) uint8 RGB.
    K: (3, 3) float64 intrinsics of the (undistorted) image.
    T_cam_lidar: (4, 4) float64 rigid transform taking LiDAR-frame points to the camera
        frame (OpenCV convention: x right, y down, z forward), so that Eq. 1 reads
        [u, v, 1]^T = K (T_cam_lidar p)_{xyz} / z.
    semantic, instance, part: optional (H, W) int32 renderer buffers. Only the procedural
        source has them; the simulated VFM (superpixels/simulated_vfm.py) reads them.
        -1 marks sky / no surface.
    """

    name: str
    image: np.ndarray
    K: np.ndarray
    T_cam_lidar: np.ndarray
    semantic: Optional[np.ndarray] = None
    instance: Optional[np.ndarray] = None
    part: Optional[np.ndarray] = None

    def __post_init__(self):
        img = np.asarray(self.image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"camera {self.name}: image must be (H,W,3) uint8, got {img.shape} {img.dtype}")
        if img.shape[0] == 0 or img.shape[1] == 0:
            raise ValueError(f"camera {self.name}: empty image {img.shape}")
        self.image = img
        self.K = _checked(self.K, (3, 3), f"camera {self.name}: K")
        self.T_cam_lidar = _checked(self.T_cam_lidar, (4, 4), f"camera {self.name}: T_cam_lidar")
        for field in ("semantic", "instance", "part"):
            buf = getattr(self, field)
            if buf is not None:
                buf = np.asarray(buf, dtype=np.int32)
                if buf.shape != img.shape[:2]:
                    raise ValueError(f"camera {self.name}: {field} buffer {buf.shape} != image {img.shape[:2]}")
                setattr(self, field, buf)

    @property
    def hw(self) -> tuple[int, int]:
        return int(self.image.shape[0]), int(self.image.shape[1])


@dataclasses.dataclass
class Boxes:
    """3D boxes of the annotated objects of a frame, in its LiDAR frame (M boxes).

    center: (M, 3) metres; size: (M, 3) as width, length, height (nuScenes' w, l, h); yaw: (M,)
    radians about z (the length axis' heading); velocity: (M, 2) m/s in the LiDAR frame's axes
    (NaN where unknown); cls: (M,) int32 class in the source's label space; instance: (M,) int32;
    attribute: (M,) str, the nuScenes attribute name ("vehicle.moving", ...; "" where none).
    """

    center: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    cls: np.ndarray
    instance: np.ndarray
    attribute: Optional[np.ndarray] = None

    def __post_init__(self):
        self.center = np.asarray(self.center, np.float64).reshape(-1, 3)
        m = len(self.center)
        self.size = np.asarray(self.size, np.float64).reshape(m, 3)
        self.yaw = np.asarray(self.yaw, np.float64).reshape(m)
        self.velocity = np.asarray(self.velocity, np.float64).reshape(m, 2)
        self.cls = np.asarray(self.cls, np.int32).reshape(m)
        self.instance = np.asarray(self.instance, np.int32).reshape(m)
        self.attribute = np.full(m, "", "<U32") if self.attribute is None else \
            np.asarray(self.attribute, "<U32").reshape(m)
        if not (np.isfinite(self.center).all() and np.isfinite(self.size).all() and np.isfinite(self.yaw).all()):
            raise ValueError("boxes: non-finite centres, sizes or yaws")
        if (self.size <= 0).any():
            raise ValueError(f"boxes: sizes must be > 0, got {self.size[(self.size <= 0).any(1)][:3].tolist()}")

    def __len__(self) -> int:
        return int(len(self.center))

    def select(self, keep) -> "Boxes":
        """The boxes where `keep` (a boolean mask or indices) holds."""
        return Boxes(*(np.asarray(a)[keep] for a in (self.center, self.size, self.yaw, self.velocity, self.cls,
                                                      self.instance, self.attribute)))


@dataclasses.dataclass
class Frame:
    """One LiDAR sweep with its cameras.

    points: (N, 3) float32, LiDAR frame, metres.
    features: (N, L) float32, intensity first (in the source's own range: 0..255 for
        nuScenes-like, 0..1 for KITTI-like, tanh-squashed for Waymo-like), then whatever the
        source has (ring index, elongation). Per-source normalisation (Eq. 11) happens later.
    cameras: list of Camera.
    pose: (4, 4) float64, LiDAR frame -> global frame.
    timestamp: seconds.
    source: a source name, e.g. "synthetic:nuscenes_like" or "nuscenes".
    labels: (N,) int32 semantic class in the source's class list (0 = ignore), or None.
    instances: (N,) int32 instance id (0 = stuff / none), or None.
    sequence: scene / sequence identifier (temporal pairs come from one sequence).
    index: position of the frame within its sequence.
    feature_names: names of the columns of `features`.
    boxes: optional Boxes of the annotated objects (detection), or None.
    """

    points: np.ndarray
    features: np.ndarray
    cameras: list
    pose: np.ndarray
    timestamp: float
    source: str
    labels: Optional[np.ndarray] = None
    instances: Optional[np.ndarray] = None
    sequence: str = ""
    index: int = 0
    feature_names: tuple = ("intensity",)
    boxes: Optional[Boxes] = None

    def __post_init__(self):
        pts = np.asarray(self.points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"frame {self.sequence}/{self.index}: points must be (N,3), got {pts.shape}")
        if not np.isfinite(pts).all():
            bad = int((~np.isfinite(pts)).any(axis=1).sum())
            raise ValueError(f"frame {self.sequence}/{self.index}: {bad} points are NaN or infinite")
        n = pts.shape[0]
        feats = np.asarray(self.features, dtype=np.float32)
        if feats.ndim == 1:
            feats = feats[:, None]
        if feats.shape[0] != n:
            raise ValueError(f"frame {self.sequence}/{self.index}: features have {feats.shape[0]} rows for {n} points")
        if len(self.feature_names) != feats.shape[1]:
            raise ValueError(f"frame {self.sequence}/{self.index}: {feats.shape[1]} feature columns but names {self.feature_names}")
        self.points, self.features = pts, feats
        self.pose = _checked(self.pose, (4, 4), f"frame {self.sequence}/{self.index}: pose")
        for field in ("labels", "instances"):
            arr = getattr(self, field)
            if arr is not None:
                arr = np.asarray(arr, dtype=np.int32)
                if arr.shape != (n,):
                    raise ValueError(f"frame {self.sequence}/{self.index}: {field} shape {arr.shape} != ({n},)")
                setattr(self, field, arr)
        self.feature_names = tuple(self.feature_names)
        if self.boxes is not None and not isinstance(self.boxes, Boxes):
            raise ValueError(f"frame {self.sequence}/{self.index}: boxes must be a Boxes, got {type(self.boxes)}")
        self.timestamp = float(self.timestamp)
        self.index = int(self.index)

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def item(self) -> str:
        """The frame's name in a prepared dataset and in VFM mask files: `<sequence>_<index:06d>`."""
        return item_name(self.sequence, self.index)

    def camera(self, name: str) -> Camera:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(f"frame {self.sequence}/{self.index} has no camera {name!r}")


def item_name(sequence: str, index: int) -> str:
    return f"{sequence}_{int(index):06d}"


def _checked(m, shape, what) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    if m.shape != shape:
        raise ValueError(f"{what} must be {shape}, got {m.shape}")
    if not np.isfinite(m).all():
        raise ValueError(f"{what} has NaN or infinite entries")
    return m
