"""The backbone of every network by `model.arch`: a MinkUNet (cylindrical or Cartesian voxels,
sparse/batch.py) or OpenPCDet's VoxelNet (a bounded Cartesian grid, sparse/grid_batch.py).
Both map (point features, SparseInput) to per-point features, so the pretraining, probing,
fine-tuning and panoptic networks take either."""
from __future__ import annotations

from .minkunet import LAYERS, MinkUNet
from .voxelnet import VoxelNet

ARCHS = tuple(LAYERS) + ("voxelnet",)


def build_backbone(arch: str, width: float = 1.0, bn_axes: tuple = (), compute_dtype: str = "float32",
                   name: str = "backbone"):
    if arch == "voxelnet":
        return VoxelNet(width, bn_axes, compute_dtype, name=name)
    if arch not in LAYERS:
        raise ValueError(f"unknown arch {arch!r}; choose from {ARCHS}")
    return MinkUNet(arch, width, bn_axes, compute_dtype, name=name)
