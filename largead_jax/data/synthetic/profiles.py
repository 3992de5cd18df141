"""Sensor profiles of the embedded scenes. They differ the way the real rigs do: beam count,
vertical field, range, intensity encoding, camera count and layout, frame rate."""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    name: str
    yaw_deg: float      # viewing direction in the LiDAR frame (0 = forward, +90 = left)
    hfov_deg: float
    width: int
    height: int
    offset: tuple = (0.0, 0.0, -0.3)  # camera centre in the LiDAR frame (m)

    def intrinsics(self) -> np.ndarray:
        f = 0.5 * self.width / np.tan(np.radians(self.hfov_deg) / 2)
        return np.array([[f, 0, (self.width - 1) / 2], [0, f, (self.height - 1) / 2], [0, 0, 1.0]])

    def T_lidar_cam(self) -> np.ndarray:
        """Camera -> LiDAR; OpenCV camera axes (x right, y down, z forward)."""
        y = np.radians(self.yaw_deg)
        fwd = np.array([np.cos(y), np.sin(y), 0.0])
        right = np.array([np.sin(y), -np.cos(y), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        T = np.eye(4)
        T[:3, :3] = np.stack([right, down, fwd], axis=1)
        T[:3, 3] = self.offset
        return T

    def T_cam_lidar(self) -> np.ndarray:
        return np.linalg.inv(self.T_lidar_cam())


@dataclasses.dataclass(frozen=True)
class LidarProfile:
    name: str
    beams: int
    elev_min_deg: float
    elev_max_deg: float
    azimuth_steps: int
    max_range: float
    height: float            # sensor height above ground (m)
    intensity: str           # "uint8" (0..255), "unit" (0..1) or "tanh"
    range_noise: float       # std of range noise (m)
    drop_prob: float         # random dropped returns
    dt: float                # seconds between consecutive frames
    cameras: tuple
    feature_names: tuple

    def elevations(self) -> np.ndarray:
        """Beam elevations in radians, ascending (ring 0 = lowest beam)."""
        return np.radians(np.linspace(self.elev_min_deg, self.elev_max_deg, self.beams))

    def azimuths(self) -> np.ndarray:
        return np.arange(self.azimuth_steps) * (2 * np.pi / self.azimuth_steps)

    def ray_dirs(self) -> np.ndarray:
        """(beams * azimuth_steps, 3) unit directions, beam-major (index = beam * A + az)."""
        el = self.elevations()[:, None]
        az = self.azimuths()[None, :]
        d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) * np.ones_like(az)], axis=-1)
        return d.reshape(-1, 3)


_NUSC_CAMS = (  # SLidR's camera order
    CameraSpec("CAM_FRONT", 0.0, 70.0, 400, 225, (0.76, 0.0, -0.33)),
    CameraSpec("CAM_FRONT_RIGHT", -55.0, 70.0, 400, 225, (0.5, -0.5, -0.33)),
    CameraSpec("CAM_BACK_RIGHT", -110.0, 70.0, 400, 225, (-0.5, -0.5, -0.33)),
    CameraSpec("CAM_BACK", 180.0, 110.0, 400, 225, (-1.0, 0.0, -0.33)),
    CameraSpec("CAM_BACK_LEFT", 110.0, 70.0, 400, 225, (-0.5, 0.5, -0.33)),
    CameraSpec("CAM_FRONT_LEFT", 55.0, 70.0, 400, 225, (0.5, 0.5, -0.33)),
)
_WAYMO_CAMS = (
    CameraSpec("FRONT", 0.0, 50.4, 384, 256, (0.2, 0.0, -0.3)),
    CameraSpec("FRONT_LEFT", 45.0, 50.4, 384, 256, (0.1, 0.3, -0.3)),
    CameraSpec("FRONT_RIGHT", -45.0, 50.4, 384, 256, (0.1, -0.3, -0.3)),
    CameraSpec("SIDE_LEFT", 90.0, 50.4, 384, 176, (0.0, 0.4, -0.3)),
    CameraSpec("SIDE_RIGHT", -90.0, 50.4, 384, 176, (0.0, -0.4, -0.3)),
)

PROFILES = {
    # HDL-32E: 32 beams, -30.67..+10.67 deg, intensity 0..255, 6 cameras, 2 Hz keyframes.
    "nuscenes_like": LidarProfile("nuscenes_like", 32, -30.67, 10.67, 1024, 70.0, 1.84, "uint8", 0.02, 0.03,
                                  0.5, _NUSC_CAMS, ("intensity", "ring")),
    # HDL-64E: 64 beams, -24.8..+2 deg, remission 0..1, one front camera, 10 Hz.
    "kitti_like": LidarProfile("kitti_like", 64, -24.8, 2.0, 1800, 100.0, 1.73, "unit", 0.02, 0.02,
                               0.1, (CameraSpec("image_2", 0.0, 81.0, 620, 188, (0.27, 0.0, -0.08)),),
                               ("intensity",)),
    # Waymo top LiDAR: 64 beams, -17.6..+2.4 deg, 75 m, tanh intensity + elongation, 5 cameras.
    "waymo_like": LidarProfile("waymo_like", 64, -17.6, 2.4, 1600, 75.0, 2.1, "tanh", 0.01, 0.02,
                               0.1, _WAYMO_CAMS, ("intensity", "elongation")),
}


def get_profile(name: str) -> LidarProfile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown synthetic profile {name!r}; choose one of {sorted(PROFILES)}") from None
