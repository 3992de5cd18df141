"""MinkUNet-18 / MinkUNet-34 (Res16UNet34C channel plan, as used by SLidR) on padded sparse
tensors, with a width multiplier for small CPU configs. Output: one feature vector per point.

Levels 0..4 are strides 1, 2, 4, 8, 16. Encoder: stem at level 0, then per stage a kernel-2
stride-2 conv and residual blocks; decoder: transposed convs reusing the strided maps, skip
concatenation, residual blocks.
"""
from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from ..sparse.device_maps import with_device_maps
from ..sparse.ops import segment_mean_rows
from .sparse_layers import BasicBlock, ConvBNReLU

PLANES = (32, 64, 128, 256, 256, 128, 96, 96)
LAYERS = {"minkunet18": (2, 2, 2, 2, 2, 2, 2, 2), "minkunet34": (2, 3, 4, 6, 2, 2, 2, 2)}
STEM = 32


def _w(c, width):
    return max(8, int(round(c * width / 8)) * 8)


class MinkUNet(nn.Module):
    """point_feats: (P, L); sp: the batch's SparseInput (sparse/batch.py).

    Returns (P, out_channels) features per point (padding rows zero).
    """

    arch: str = "minkunet34"
    width: float = 1.0
    bn_axes: tuple = ()   # synchronised batch norm over these mapped axes (data parallelism)
    compute_dtype: str = "float32"  # "bfloat16": bf16 conv products, fp32 accumulation (accelerator convs)

    @property
    def out_channels(self) -> int:
        return _w(PLANES[-1], self.width)

    @nn.compact
    def __call__(self, point_feats, sp, train: bool):
        if self.arch not in LAYERS:
            raise ValueError(f"unknown arch {self.arch!r}; choose from {sorted(LAYERS)}")
        layers = LAYERS[self.arch]
        planes = [_w(p, self.width) for p in PLANES]
        sp = with_device_maps(sp)   # a batch shipped with coordinates only (model.maps="device")
        nv0 = sp.voxel_mask[0].shape[0]
        pv = sp.point_voxel
        # points -> voxels: mean of the point features in each voxel (padding points drop out)
        x = segment_mean_rows(point_feats, jnp.where(sp.point_mask, pv, nv0), nv0)
        kw = dict(bn_axes=self.bn_axes, compute_dtype=self.compute_dtype)
        x = ConvBNReLU(_w(STEM, self.width), **kw)(x, sp, 0, train)
        x = ConvBNReLU(_w(STEM, self.width), **kw)(x, sp, 0, train)
        skips = [x]
        for s in range(4):  # encoder: level s -> s+1
            x = ConvBNReLU(x.shape[-1], kind="down", **kw)(x, sp, s, train)
            for _ in range(layers[s]):
                x = BasicBlock(planes[s], **kw)(x, sp, s + 1, train)
            skips.append(x)
        for s in range(4):  # decoder: level 4-s -> 3-s
            lvl = 3 - s
            x = ConvBNReLU(planes[4 + s], kind="up", **kw)(x, sp, lvl, train)
            x = jnp.concatenate([x, skips[lvl]], axis=-1)
            for _ in range(layers[4 + s]):
                x = BasicBlock(planes[4 + s], **kw)(x, sp, lvl, train)
        # voxels -> points (padding points read row 0 and are zeroed)
        feats = jnp.take(x, jnp.minimum(pv, nv0 - 1), axis=0)
        return jnp.where(sp.point_mask[:, None], feats, 0)
