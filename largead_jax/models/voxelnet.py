"""VoxelNet: OpenPCDet's `VoxelResBackBone8x` (the backbone of CenterPoint / SECOND in the
paper's detection table) on the bounded Cartesian grid of sparse/grid_batch.py, with per-point
features so that every LargeAD loss and the segmentation heads can train it like the MinkUNet.

Layout (channels at width 1, as OpenPCDet; BN eps 1e-3, torch momentum 0.01):
    conv_input  submanifold 3x3x3 -> 16, BN, ReLU                      level 0
    conv1       2 residual blocks (two submanifold convs with bias)      level 0
    conv2..4    strided conv (no bias), BN, ReLU, 2 residual blocks      levels 1, 2, 3: 32, 64, 128
    conv_out    (3, 1, 1) stride (2, 1, 1) conv -> 128, BN, ReLU         level 4 (8x, the BEV volume)
The parameter names follow OpenPCDet's modules (export.py maps them to its state_dict).

Per-point features: each point reads its level-0 voxel's conv1 features and, through the
centre-most tap of each strided conv, the conv2, conv3 and conv4 features of the voxels above
it (nearest-neighbour upsampling), concatenated and projected to 128 channels. SLidR pretrains
its VoxelNet on upsampled coarse features too; reading every stage keeps the full-resolution
detail that a 16-channel first stage alone lacks.
"""
from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from ..sparse.ops import segment_mean_rows
from .sparse_layers import MaskedBatchNorm, SparseConv

CHANNELS = (16, 32, 64, 128)
OUT = 128
BN = dict(momentum=0.99, epsilon=1e-3)     # torch's momentum 0.01 is flax's 0.99
STRIDED_VOLUMES = (27, 27, 27, 3)


def _w(c, width):
    return max(8, int(round(c * width / 8)) * 8)


class GridConvBN(nn.Module):
    """conv (submanifold at `level`, or the strided map level -> level + 1), BN, optional ReLU."""

    features: int
    strided: bool = False
    relu: bool = True
    use_bias: bool = False
    bn_axes: tuple = ()
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x, sp, level: int, train: bool):
        if self.strided:
            m, out_level, kv, centre = sp.down[level], level + 1, STRIDED_VOLUMES[level], None
        else:
            m, out_level, kv = sp.sub[level], level, 27
            centre = sp.voxel_mask[level]
        mask = sp.voxel_mask[out_level]
        y = SparseConv(self.features, kv, self.compute_dtype, self.use_bias, name="conv")(x, m, mask.shape[0],
                                                                                          centre_mask=centre)
        y = MaskedBatchNorm(axis_names=self.bn_axes, name="bn", **BN)(y, mask, not train)
        return nn.relu(y) if self.relu else y


class GridBlock(nn.Module):
    """OpenPCDet's SparseBasicBlock: two submanifold convs with bias, BN, identity shortcut."""

    features: int
    bn_axes: tuple = ()
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x, sp, level: int, train: bool):
        kw = dict(use_bias=True, bn_axes=self.bn_axes, compute_dtype=self.compute_dtype)
        y = GridConvBN(self.features, name="conv1", **kw)(x, sp, level, train)
        y = GridConvBN(self.features, relu=False, name="conv2", **kw)(y, sp, level, train)
        return nn.relu(y + x)


class VoxelNet(nn.Module):
    """point_feats (P, L); sp: a grid batch's SparseInput. Returns (P, out_channels) per-point
    features, and with `volume=True` also the conv_out features (V_4, 128 w) of level 4."""

    width: float = 1.0
    bn_axes: tuple = ()
    compute_dtype: str = "float32"

    @property
    def out_channels(self) -> int:
        return _w(OUT, self.width)

    @nn.compact
    def __call__(self, point_feats, sp, train: bool, volume: bool = False):
        if len(sp.parents) != 3 or len(sp.down) != 4:
            raise ValueError("VoxelNet needs a grid batch (sparse/grid_batch.py: model.arch='voxelnet')")
        ch = [_w(c, self.width) for c in CHANNELS]
        kw = dict(bn_axes=self.bn_axes, compute_dtype=self.compute_dtype)
        nv0 = sp.voxel_mask[0].shape[0]
        pv = jnp.where(sp.point_mask, sp.point_voxel, nv0)
        x = segment_mean_rows(point_feats, pv, nv0)     # mean of the point features per voxel (MeanVFE)
        x = GridConvBN(ch[0], name="conv_input", **kw)(x, sp, 0, train)
        stages = []
        for s in range(4):
            if s:
                x = GridConvBN(ch[s], strided=True, name=f"conv{s + 1}_0", **kw)(x, sp, s - 1, train)
            for b in range(2):
                x = GridBlock(ch[s], name=f"conv{s + 1}_{b + (1 if s else 0)}", **kw)(x, sp, s, train)
            stages.append(x)
        out = GridConvBN(_w(OUT, self.width), strided=True, name="conv_out", **kw)(x, sp, 3, train)
        # per point: its voxel at every stage (padding rows read an appended zero row)
        rows, parts = pv, []
        for s, f in enumerate(stages):
            if s:
                par = jnp.concatenate([sp.parents[s - 1], jnp.array([stages[s].shape[0]], jnp.int32)])
                rows = par[rows]
            parts.append(jnp.concatenate([f, jnp.zeros((1, f.shape[1]), f.dtype)])[rows])
        feats = nn.Dense(self.out_channels, name="point_out")(jnp.concatenate(parts, axis=-1))
        feats = jnp.where((pv < nv0)[:, None], feats, 0)
        return (feats, out) if volume else feats
