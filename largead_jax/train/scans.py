"""Scans -> one padded batch: the single path from per-scan host arrays to the `Batch` the
jitted steps read (pretraining, fine-tuning, probing and evaluation all go through `collate`).

Per scan the caller provides the points as the network sees them (augmented, cropped), their
normalised features and any per-point integer arrays (superpoint ids, temporal ids, labels);
`collate` voxelises the scans together (sparse/batch.py picks the smallest bucket that holds
them), pads every per-point array to the point capacity and adds the occupancy channel.
"""
from __future__ import annotations

import numpy as np

from ..sparse.batch import CAPACITY_KEYS, build_batch, point_features
from .batch import Batch
from ..sparse.grid_batch import build_grid_batch


def resolved_maps(model_cfg) -> str:
    """Where a batch's kernel maps are built: model.maps, with "auto" = "device" (coordinates
    only, tables in the jitted step) when this process's JAX backend is an accelerator and the
    conv reads tables (the MinkUNet, sparse_kernel auto / table / pallas), else "host". Decided
    in the process that runs the steps (the pretraining loader resolves it before it spawns
    workers, which must not start the accelerator's backend)."""
    mc = model_cfg
    if mc.maps != "auto":
        return mc.maps
    import jax

    tables = mc.arch != "voxelnet" and mc.sparse_kernel in ("auto", "table", "pallas")
    return "device" if tables and jax.default_backend() != "cpu" else "host"


def voxelise(points: list, model_cfg, buckets, min_points: int = 0, keys: str = CAPACITY_KEYS):
    """The SparseBatch of the scans for `model_cfg.arch`: the MinkUNet's unbounded grid
    (model.grid, model.voxel_size, model.levels) or VoxelNet's bounded Cartesian one
    (model.point_range, model.voxel_size as x, y, z)."""
    mc = model_cfg
    if mc.arch == "voxelnet":
        return build_grid_batch(points, tuple(mc.point_range), tuple(mc.voxel_size), tuple(buckets),
                                min_points=min_points, keys=keys)
    return build_batch(points, levels=mc.levels, grid=mc.grid, voxel_size=tuple(mc.voxel_size), buckets=tuple(buckets),
                       min_points=min_points, keys=keys, maps=resolved_maps(mc))


def collate(points: list, feats: list, model_cfg, buckets, per_point: dict | None = None, fill: dict | None = None,
            min_points: int = 0) -> tuple:
    """(SparseBatch, Batch) of the scans. per_point: name -> list of (N_b,) int arrays, padded
    with `fill[name]` (default -1) and placed in the Batch field of that name."""
    sb = voxelise(points, model_cfg, buckets, min_points)
    return sb, batch_of(sb, feats, per_point, fill)


def batch_of(sb, feats: list, per_point: dict | None = None, fill: dict | None = None) -> Batch:
    """The Batch of an already voxelised SparseBatch (see collate)."""
    P = sb.capacity.points
    fields = {}
    for name, arrays in (per_point or {}).items():
        a = np.full(P, (fill or {}).get(name, -1), np.int32)
        flat = np.concatenate(arrays) if arrays else np.zeros(0, np.int32)
        a[:len(flat)] = flat
        fields[name] = a
    return Batch(point_feats=point_features(np.concatenate(feats), P), sparse=sb.arrays(), **fields)
