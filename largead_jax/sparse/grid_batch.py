"""Scans -> one padded batch on a bounded Cartesian grid, with the kernel maps of OpenPCDet's
`VoxelResBackBone8x` (the VoxelNet of the paper's detection table; spconv's conv rules).

The grid covers `point_range` (x0, y0, z0, x1, y1, z1) in voxels of `voxel_size` (x, y, z);
coordinates are [batch, z, y, x] as OpenPCDet's voxel coordinates, and the z extent has one
more cell than the range (OpenPCDet's `sparse_shape = grid_size[::-1] + [1, 0, 0]`). Levels:

    0  the input grid                      submanifold 3x3x3 (conv_input, conv1)
    1  k3 s2 p1 of level 0                 submanifold (conv2's blocks)
    2  k3 s2 p1 of level 1                 submanifold (conv3)
    3  k3 s2 p(0, 1, 1) of level 2         submanifold (conv4)
    4  k(3, 1, 1) s(2, 1, 1) p0 of level 3 (conv_out: the 8x-stride volume the BEV head reads)

Points outside the range have no voxel (as OpenPCDet's range mask drops them): their
per-point features are zero and the batch counts them in `outside`.
"""
from __future__ import annotations

import functools

import numpy as np

from ..defaults import GRID_RANGE, GRID_VOXEL
from .batch import Capacity, SparseBatch, Voxelised, assemble
from .kernel_map import conv_out_shape, conv_pairs

# (kernel, stride, padding) of levels 0 -> 1 -> 2 -> 3 -> 4 (OpenPCDet's conv2, conv3, conv4, conv_out)
STRIDED = (((3, 3, 3), 2, 1), ((3, 3, 3), 2, 1), ((3, 3, 3), 2, (0, 1, 1)), ((3, 1, 1), (2, 1, 1), 0))
SUB_LEVELS = 4
# Measured on the embedded scans (0.1 x 0.1 x 0.2 m, levels relative to level 0): a kernel-3
# stride-2 conv dilates, so level 1 holds 0.64-1.35x the voxels of level 0 on full scans, then
# 0.28-0.70, 0.16-0.30, 0.13-0.23; on the sparse spatial crops of pretraining (about a point per
# voxel) 1.73, 1.14, 0.84, 0.74. The 3x3x3 maps have 5-14 pairs per voxel (centre excluded), the
# strided ones 2.8-4.0 per input voxel (8 at most), conv_out 1.4. Bounds with headroom; a batch
# beyond them moves up one bucket.
LEVEL_RATIO = (1.0, 2.0, 1.4, 1.05, 0.95)
SUB_PAIRS = (8, 14, 16, 17)
DOWN_PAIRS = (5.0, 5.0, 5.0, 2.0)
DEFAULT_RANGE, DEFAULT_VOXEL = GRID_RANGE, GRID_VOXEL   # nuScenes' range in OpenPCDet / SLidR (defaults.py)


def grid_shape(point_range, voxel_size) -> tuple:
    """(Z + 1, Y, X) cells of the input grid, OpenPCDet's sparse_shape."""
    lo, hi = np.asarray(point_range[:3], np.float64), np.asarray(point_range[3:], np.float64)
    n = np.round((hi - lo) / np.asarray(voxel_size, np.float64)).astype(np.int64)
    if (n <= 0).any():
        raise ValueError(f"point_range {tuple(point_range)} with voxel_size {tuple(voxel_size)} is an empty grid")
    return int(n[2]) + 1, int(n[1]), int(n[0])


def level_shapes(point_range, voxel_size) -> list:
    shapes = [grid_shape(point_range, voxel_size)]
    for k, s, p in STRIDED:
        shapes.append(conv_out_shape(shapes[-1], k, s, p))
    return shapes


def capacity(bucket: int, max_block: int = 2048) -> Capacity:
    return Capacity.planned(bucket, LEVEL_RATIO, SUB_PAIRS, DOWN_PAIRS, [int(np.prod(k)) for k, _, _ in STRIDED],
                            max_block)


def _parents(n_in: int, pairs, kernel) -> np.ndarray:
    """(n_in,) the output row each input reaches through its most central tap, -1 for none."""
    i, o, k = pairs
    taps = np.array(np.unravel_index(k, kernel)).T
    dist = np.abs(taps - (np.asarray(kernel) - 1) / 2).sum(1)
    order = np.lexsort((k, dist, i))
    first = np.ones(len(order), bool)
    first[1:] = i[order][1:] != i[order][:-1]
    out = np.full(n_in, -1, np.int64)
    out[i[order][first]] = o[order][first]
    return out


def voxel_coords(points, point_range, voxel_size):
    """((N,) bool inside the range, (N, 3) int64 [z, y, x] cells of the inside points)."""
    pts = np.asarray(points, np.float64)
    lo = np.asarray(point_range[:3], np.float64)
    q = np.floor((pts - lo) / np.asarray(voxel_size, np.float64)).astype(np.int64)
    z1, y1, x1 = grid_shape(point_range, voxel_size)
    inside = (q >= 0).all(1) & (q[:, 0] < x1) & (q[:, 1] < y1) & (q[:, 2] < z1 - 1)
    return inside, q[inside][:, ::-1]


def build_grid_batch(point_sets, point_range=DEFAULT_RANGE, voxel_size=DEFAULT_VOXEL, buckets=(16384, 32768, 65536),
                     max_block: int = 2048, min_points: int = 0, keys: str = "model.buckets") -> SparseBatch:
    """The VoxelNet batch of scans (list of (N_b, 3) arrays in metres); see the module text."""
    from .voxelize import pack, unpack

    coords0, p2v, pb, offs, outside = [], [], [], 0, 0
    for b, pts in enumerate(point_sets):
        inside, q = voxel_coords(pts, point_range, voxel_size)
        outside += int((~inside).sum())
        keys4 = pack(np.concatenate([np.full((len(q), 1), b, np.int64), q], axis=1))
        uniq, inv = np.unique(keys4, return_inverse=True)
        coords0.append(unpack(uniq))
        v = np.full(len(pts), -1, np.int64)   # outside points -> the dropped row (set in assemble)
        v[inside] = inv.reshape(-1) + offs
        p2v.append(v)
        pb.append(np.full(len(pts), b, np.int32))
        offs += len(uniq)
    coords = [np.concatenate(coords0) if coords0 else np.zeros((0, 4), np.int64)]
    shapes = level_shapes(point_range, voxel_size)
    downs, parents = [], []
    for l, (k, s, p) in enumerate(STRIDED):
        coarse, pairs = conv_pairs(coords[-1], k, s, p, shapes[l + 1])
        downs.append(pairs)
        if l < SUB_LEVELS - 1:
            parents.append(_parents(len(coords[-1]), pairs, k))
        coords.append(coarse)
    vox = Voxelised(tuple(len(p) for p in point_sets), p2v, pb, coords, downs,
                    tuple(int(np.prod(k)) for k, _, _ in STRIDED), tuple(parents), outside)
    return assemble(vox, functools.partial(capacity, max_block=max_block), tuple(buckets), min_points, keys)
