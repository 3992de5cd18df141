"""Voxelisation on the host (numpy): points -> integer voxel coordinates, unique voxels per scan,
point <-> voxel maps, several scans batched with the batch index as the first coordinate.

Grids:
- cylindrical (rho 0.1 m, phi 1 degree, z 0.1 m): the paper's voxels (Cylinder3D-style). The
  azimuth does not wrap (voxels at 359 and 0 degrees are not neighbours), as in the MinkowskiEngine
  pipelines the paper builds on.
- cartesian (x, y, z at one size).
Coordinates are shifted per scan to be non-negative; convolutions are translation invariant.
"""
from __future__ import annotations

import numpy as np


def grid_coords(points: np.ndarray, grid: str = "cylindrical", voxel_size=(0.1, 1.0, 0.1)) -> np.ndarray:
    """(N, 3) int64 non-negative voxel coordinates of (N, 3) points."""
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {pts.shape}")
    if grid == "cylindrical":
        rho = np.hypot(pts[:, 0], pts[:, 1])
        phi = np.degrees(np.arctan2(pts[:, 1], pts[:, 0])) + 180.0
        q = np.stack([rho / voxel_size[0], phi / voxel_size[1], pts[:, 2] / voxel_size[2]], axis=1)
    elif grid == "cartesian":
        size = np.broadcast_to(np.asarray(voxel_size, np.float64), (3,))
        q = pts / size
    else:
        raise ValueError(f"unknown grid {grid!r}: 'cylindrical' or 'cartesian'")
    c = np.floor(q).astype(np.int64)
    if len(c):
        c -= c.min(axis=0)
    return c


def unique_voxels(coords: np.ndarray):
    """(voxel coords (V, 3), point -> voxel index (N,)) with voxels in lexicographic order."""
    if len(coords) == 0:
        return np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    key = pack(np.concatenate([np.zeros((len(coords), 1), np.int64), coords], axis=1))
    uniq, inv = np.unique(key, return_inverse=True)
    return unpack(uniq)[:, 1:], inv.reshape(-1)


# Keys: batch in the top bits, then x, y, z; 15 bits each is 3.2 km at 0.1 m voxels. numpy
# int64 on the host, so no 32-bit truncation can occur (JAX would be 32-bit without x64).
_BITS = 15
_MAXC = (1 << _BITS) - 1


def pack(coords4: np.ndarray) -> np.ndarray:
    c = np.asarray(coords4, np.int64)
    if len(c) and (c[:, 1:].min() < 0 or c[:, 1:].max() > _MAXC or c[:, 0].min() < 0 or c[:, 0].max() > 4095):
        raise ValueError(f"voxel coordinates out of the key range [0, {_MAXC}] (batch < 4096)")
    return (c[:, 0] << (3 * _BITS)) | (c[:, 1] << (2 * _BITS)) | (c[:, 2] << _BITS) | c[:, 3]


def key_step(offsets3) -> np.ndarray:
    """(K,) key change of moving a voxel by each (K, 3) offset of columns 1..3: pack(c + d) equals
    pack(c) + key_step(d) while c and c + d are both in the key range (no field borrows or carries)."""
    d = np.asarray(offsets3, np.int64)
    return (d[:, 0] << (2 * _BITS)) + (d[:, 1] << _BITS) + d[:, 2]


def unpack(keys: np.ndarray) -> np.ndarray:
    k = np.asarray(keys, np.int64)
    return np.stack([k >> (3 * _BITS), (k >> (2 * _BITS)) & _MAXC, (k >> _BITS) & _MAXC, k & _MAXC], axis=1)
