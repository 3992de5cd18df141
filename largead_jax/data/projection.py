"""Point -> pixel projection (Eq. 1) and the extrinsic perturbation of the misalignment study.

[u, v, 1]^T = K (T_cam_lidar [x, y, z, 1]^T)_{xyz} / z_cam. A point is matched to a camera when
its depth exceeds `min_depth` (1 m, as nuscenes-devkit / SLidR) and its pixel lies strictly
inside the image (0 < u < W-1, 0 < v < H-1). Pixel indices are the rounded coordinates.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .frame import Camera, Frame


@dataclasses.dataclass
class Projection:
    """Matches of one camera: point indices and their (row, col) pixel, plus exact uv, depth."""

    camera: str
    point_idx: np.ndarray   # (P,) int64 into frame.points
    pixels: np.ndarray      # (P, 2) int64 (row, col)
    uv: np.ndarray          # (P, 2) float64 (u = col, v = row), unrounded
    depth: np.ndarray       # (P,) float64


def scaled_intrinsics(K, hw0, hw) -> np.ndarray:
    """K of an image resized from hw0 to hw = (H, W). Pixel centres sit at integer coordinates,
    so u' = (u + 0.5) * s - 0.5."""
    sx, sy = hw[1] / hw0[1], hw[0] / hw0[0]
    K2 = np.array(K, np.float64)
    K2[0, 0] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = (K2[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K2[1, 2] + 0.5) * sy - 0.5
    return K2


def project_points(points: np.ndarray, K: np.ndarray, T_cam_lidar: np.ndarray, hw: tuple[int, int],
                   min_depth: float = 1.0):
    """Returns (point_idx, pixels (row, col), uv, depth) for the points that land in the image."""
    pts = np.asarray(points, np.float64)
    cam = pts @ T_cam_lidar[:3, :3].T + T_cam_lidar[:3, 3]
    depth = cam[:, 2]
    front = depth > min_depth
    safe = np.where(front, depth, 1.0)
    uvw = cam @ np.asarray(K, np.float64).T
    u, v = uvw[:, 0] / safe, uvw[:, 1] / safe
    h, w = hw
    ok = front & (u > 0) & (u < w - 1) & (v > 0) & (v < h - 1)
    idx = np.nonzero(ok)[0]
    uv = np.stack([u[idx], v[idx]], axis=1)
    pix = np.stack([np.rint(v[idx]), np.rint(u[idx])], axis=1).astype(np.int64)
    return idx, pix, uv, depth[idx]


def project_frame(frame: Frame, min_depth: float = 1.0, cameras=None) -> list[Projection]:
    """One Projection per camera of the frame (or of `cameras`, a list overriding calibration)."""
    out = []
    for cam in cameras if cameras is not None else frame.cameras:
        idx, pix, uv, d = project_points(frame.points, cam.K, cam.T_cam_lidar, cam.hw, min_depth)
        out.append(Projection(cam.name, idx, pix, uv, d))
    return out


def _rotation(axis_angle: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(axis_angle))
    if theta < 1e-12:
        return np.eye(3)
    k = axis_angle / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


def perturb_extrinsics(T_cam_lidar: np.ndarray, percent: float, rng: np.random.Generator,
                       max_rotation_deg: float = 10.0, max_translation_m: float = 1.0) -> np.ndarray:
    """Camera-LiDAR misalignment at `percent` % (the paper's 1 / 5 / 10 % study).

    Our reading: a rotation about a random axis by percent% of `max_rotation_deg` and a translation
    along a random direction of percent% of `max_translation_m`, composed on the LiDAR side
    (T' = T_cam_lidar @ delta). At 10 %: 1 degree and 10 cm.
    """
    if percent < 0:
        raise ValueError(f"perturbation percent must be >= 0, got {percent}")
    frac = percent / 100.0
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    delta = np.eye(4)
    delta[:3, :3] = _rotation(axis * np.radians(max_rotation_deg * frac))
    delta[:3, 3] = direction * max_translation_m * frac
    return T_cam_lidar @ delta


def perturbed_cameras(frame: Frame, percent: float, rng: np.random.Generator) -> list[Camera]:
    """The frame's cameras with perturbed extrinsics (images and intrinsics unchanged)."""
    return [dataclasses.replace(c, T_cam_lidar=perturb_extrinsics(c.T_cam_lidar, percent, rng)) for c in frame.cameras]
