"""What the readers share: checked binary / image reads, rigid transforms, label maps.

Every failure names the file and the problem (`ReaderError`); the preparation step can turn a
frame's ReaderError into a counted, logged skip when a source's config says `on_error="skip"`.
"""
from __future__ import annotations

from pathlib import Path

import cv2
from collections.abc import Sequence

import numpy as np

from ..frame import item_name


class ReaderError(ValueError):
    """A dataset file is missing, truncated, inconsistent or undecodable."""


def read_float32(path, columns: int) -> np.ndarray:
    """(N, columns) float32 from a raw little-endian file, refusing truncated files and NaNs."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ReaderError(f"{path}: missing point file") from None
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
    path = Path(path)
    try:
        lab = np.fromfile(path, dtype=dtype)
    except FileNotFoundError:
        raise ReaderError(f"{path}: missing label file") from None
    if path.stat().st_size % np.dtype(dtype).itemsize:
        raise ReaderError(f"{path}: size {path.stat().st_size} is not a multiple of {np.dtype(dtype).itemsize} bytes")
    if len(lab) != count:
        raise ReaderError(f"{path}: {len(lab)} labels for a scan of {count} points")
    return lab


def read_image(path) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    path = Path(path)
    if not path.exists():
        raise ReaderError(f"{path}: missing image")
    img = cv2.imdecode(np.fromfile(path, np.uint8), cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise ReaderError(f"{path}: undecodable or empty image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def quaternion_matrix(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z) (nuScenes / pyquaternion order)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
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
    T = np.eye(4)
    T[:3, :3] = quaternion_matrix(rotation_wxyz)
    T[:3, 3] = translation
    return T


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
