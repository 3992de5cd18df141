"""What the readers share: checked binary / image reads, paths confined to the dataset, the
checks every frame passes, rigid transforms, label maps.

Every failure names the file and the problem (`ReaderError`); the preparation step turns any
failure of one frame into a counted, logged skip when a source's config says `on_error="skip"`.
Sizes written in files are checked before anything is allocated for them.
"""
from __future__ import annotations

import struct
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ...common.errors import ExpectedError
from ...common.files import MAX_FILE_BYTES, checked_file
from ..frame import item_name

MAX_RANGE = 250.0          # metres: beyond every automotive LiDAR's range (a point 5 km away is corrupt)
MIN_IMAGE_SIDE = 32        # pixels: smaller "camera images" are placeholders, not images
MAX_IMAGE_PIXELS = 50_000_000
MAX_TEXT_BYTES = 256 << 20  # a calibration, pose or timestamp list: text tables of one sequence


class ReaderError(ExpectedError, ValueError):
    """A dataset file is missing, truncated, inconsistent or undecodable."""


def regular_file(path, what: str, limit: int = MAX_FILE_BYTES) -> Path:
    """`path` if it is a regular file of a plausible size (not a directory, a device, a pipe)."""
    return checked_file(path, what, ReaderError, limit)


def confined(root, rel: str, what: str) -> Path:
    """root / rel, refused when a table's file name leaves the dataset folder (`..`, absolute
    paths, links pointing out) or is empty; it must be a regular file (regular_file)."""
    if not isinstance(rel, str) or not rel.strip():
        raise ReaderError(f"{root}: empty file name for a {what}")
    base = Path(root).resolve()
    path = (base / rel).resolve()
    if base != path and base not in path.parents:
        raise ReaderError(f"{root}: the {what} {rel!r} is outside the dataset folder")
    return regular_file(path, what)


def read_float32(path, columns: int) -> np.ndarray:
    """(N, columns) float32 from a raw little-endian file, refusing truncated files and NaNs."""
    path = regular_file(path, "point file")
    raw = path.read_bytes()
    row = 4 * columns
    if len(raw) % row:
        raise ReaderError(f"{path}: {len(raw)} bytes is not a whole number of {columns}-float32 points "
                          f"(truncated file?)")
    pts = np.frombuffer(raw, "<f4").reshape(-1, columns)
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        raise ReaderError(f"{path}: {int(bad.sum())} points have NaN or infinite values (first at row "
                          f"{int(np.argmax(bad))})")
    return pts.copy()


def read_labels(path, dtype, count: int) -> np.ndarray:
    path = regular_file(path, "label file")
    lab = np.fromfile(path, dtype=dtype)
    if path.stat().st_size % np.dtype(dtype).itemsize:
        raise ReaderError(f"{path}: size {path.stat().st_size} is not a multiple of {np.dtype(dtype).itemsize} bytes")
    if len(lab) != count:
        raise ReaderError(f"{path}: {len(lab)} labels for a scan of {count} points")
    return lab


def image_size(data: bytes):
    """(height, width) from a PNG's or JPEG's header, without decoding; None if neither."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24:
        w, h = struct.unpack(">II", data[16:24])
        return int(h), int(w)
    if data[:2] == b"\xff\xd8":
        i = 2
        while i + 9 < len(data):
            if data[i] != 0xFF:
                return None
            marker = data[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            (seg,) = struct.unpack(">H", data[i + 2:i + 4])
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # start of frame
                h, w = struct.unpack(">HH", data[i + 5:i + 9])
                return int(h), int(w)
            i += 2 + seg
    return None


def decode_image(data: bytes, where, expect_hw=None) -> np.ndarray:
    """(H, W, 3) uint8 RGB from encoded bytes; the header's size is checked (against
    `expect_hw`, what the calibration says, and MAX_IMAGE_PIXELS) before anything is decoded."""
    hw = image_size(data)
    if hw is not None:
        if hw[0] * hw[1] > MAX_IMAGE_PIXELS:
            raise ReaderError(f"{where}: a {hw[0]}x{hw[1]} image is larger than {MAX_IMAGE_PIXELS} pixels")
        if expect_hw is not None and tuple(hw) != tuple(expect_hw):
            raise ReaderError(f"{where}: image is {hw[0]}x{hw[1]}, the calibration says {expect_hw[0]}x{expect_hw[1]}")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise ReaderError(f"{where}: undecodable or empty image")
    if expect_hw is not None and img.shape[:2] != tuple(expect_hw):
        raise ReaderError(f"{where}: image is {img.shape[0]}x{img.shape[1]}, the calibration says "
                          f"{expect_hw[0]}x{expect_hw[1]}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_image(path, expect_hw=None) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file (decode_image's checks)."""
    path = regular_file(path, "image")
    return decode_image(path.read_bytes(), path, expect_hw)


def quaternion_matrix(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z) (nuScenes / pyquaternion order); a
    quaternion that is not finite or far from unit length is refused."""
    q = np.asarray(q, np.float64)
    n = float(np.linalg.norm(q)) if q.shape == (4,) and np.isfinite(q).all() else float("nan")
    if not abs(n - 1.0) < 1e-3:
        raise ReaderError(f"rotation {q.tolist()} is not a unit quaternion (norm {n})")
    w, x, y, z = q / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def matrix_quaternion(R) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix, w >= 0 (the inverse of quaternion_matrix)."""
    R = np.asarray(R, np.float64)
    t = np.trace(R)
    if t > 0:
        s = 2 * np.sqrt(t + 1)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2 * np.sqrt(1 + R[i, i] - R[j, j] - R[k, k])
        q = np.zeros(4)
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q, np.float64)
    return q if q[0] >= 0 else -q


def transform(translation, rotation_wxyz) -> np.ndarray:
    t = np.asarray(translation, np.float64)
    if t.shape != (3,) or not np.isfinite(t).all():
        raise ReaderError(f"translation {t.tolist()} is not 3 finite numbers")
    T = np.eye(4)
    T[:3, :3] = quaternion_matrix(rotation_wxyz)
    T[:3, 3] = t
    return T


def rigid_problem(T) -> str | None:
    """Why a 4x4 matrix is not a rigid transform (finite, orthonormal rotation with det +1,
    last row 0 0 0 1), or None."""
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return "not a finite 4x4 matrix"
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or abs(np.linalg.det(R) - 1.0) > 1e-3:
        return "its rotation is not orthonormal with determinant +1"
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        return "its last row is not 0 0 0 1"
    return None


def check_frame(frame, where, max_range: float = MAX_RANGE, num_classes: int | None = None):
    """The checks every frame passes before the later stages see it; ReaderError naming `where`
    (the frame's file or record) otherwise. Returns the frame."""
    if frame.num_points == 0:
        raise ReaderError(f"{where}: empty scan (0 points)")
    far = np.abs(frame.points).max(axis=1) > max_range
    if far.any():
        k = int(np.argmax(far))
        raise ReaderError(f"{where}: {int(far.sum())} points beyond {max_range:g} m (first at row {k}: "
                          f"{frame.points[k].tolist()}); not a LiDAR scan of this source")
    why = rigid_problem(frame.pose)
    if why:
        raise ReaderError(f"{where}: the pose is not rigid ({why})")
    if frame.labels is not None and num_classes is not None:
        bad = (frame.labels < 0) | (frame.labels >= num_classes)
        if bad.any():
            raise ReaderError(f"{where}: label {int(frame.labels[bad][0])} outside the {num_classes} classes")
    if frame.instances is not None and (frame.instances < 0).any():
        raise ReaderError(f"{where}: negative instance id {int(frame.instances.min())}")
    for cam in frame.cameras:
        h, w = cam.hw
        if min(h, w) < MIN_IMAGE_SIDE:
            raise ReaderError(f"{where}: camera {cam.name} image is {h}x{w}, smaller than {MIN_IMAGE_SIDE} pixels")
        K = cam.K
        if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]) and 0 <= K[0, 2] <= w
                and 0 <= K[1, 2] <= h):
            raise ReaderError(f"{where}: camera {cam.name} intrinsics {K.tolist()} do not project into its {h}x{w} "
                              "image (focal lengths > 0, principal point inside, last row 0 0 1)")
        why = rigid_problem(cam.T_cam_lidar)
        if why:
            raise ReaderError(f"{where}: camera {cam.name} extrinsics are not rigid ({why})")
    return frame


def lookup_table(mapping: dict, size: int | None = None, default: int = 0) -> np.ndarray:
    """Dense int32 array lut[raw] = mapped (raw ids not in `mapping` -> default)."""
    n = max(max(mapping) + 1, size or 0)
    lut = np.full(n, default, np.int32)
    for k, v in mapping.items():
        lut[int(k)] = int(v)
    return lut


def apply_lut(lut: np.ndarray, raw: np.ndarray, path) -> np.ndarray:
    raw = np.asarray(raw, np.int64)
    if len(raw) and (raw.min() < 0 or raw.max() >= len(lut)):
        raise ReaderError(f"{path}: raw label {int(raw.max())} is outside the label map (0..{len(lut) - 1})")
    return lut[raw]


class ItemSource(Sequence):
    """Base of the readers: `self.items` lists (sequence, index in sequence, ...) per frame."""

    items: list

    def __len__(self):
        return len(self.items)

    def item_name(self, i) -> str:
        """The prepared item name of frame i without reading it (Frame.item)."""
        seq, k = self.items[int(i)][:2]
        return item_name(seq, k)

    def describe(self, i) -> str:
        """Where frame i comes from (its file or record), for errors."""
        return f"{getattr(self, 'root', '?')}: frame {self.item_name(i)}"

    def inputs(self, i) -> list[Path]:
        """The dataset files frame i is read from (present or not): its prepared item is redone
        when one of them changes, appears or disappears."""
        raise NotImplementedError
