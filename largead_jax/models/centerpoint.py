"""CenterPoint (Yin et al., CVPR 2021) on the VoxelNet backbone, in OpenPCDet's layout:
height compression of the 8x-stride volume to a bird's-eye-view map, a small 2D neck, and one
head per class group (CenterPoint's multi-group head: each group has its own centre heatmap
and its own regression of offset (2), z (1), log-size (3), cos / sin yaw (2), velocity (2)).

Targets and the decoding live in downstream/detection_targets.py; this module is the network
and its loss. Heatmap logits start at -2.19 (a prior of 0.1, CenterNet's initialisation).
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from .voxelnet import VoxelNet

REG_DIMS = 10                      # dx, dy, z, log l, log w, log h, cos, sin, vx, vy
HEATMAP_PRIOR = -2.19


def to_bev(volume, cell, shape):
    """Scatter level-4 voxel features (V, C) to a dense (B, Y, X, D * C) map; `cell` (V,) is each
    voxel's flat index in (B, D, Y, X) (-1: padding), `shape` that (B, D, Y, X)."""
    b, d, y, x = shape
    c = volume.shape[-1]
    flat = jnp.zeros((b * d * y * x + 1, c), volume.dtype)
    flat = flat.at[jnp.where(cell >= 0, cell, b * d * y * x)].set(volume)[:-1]
    return flat.reshape(b, d, y, x, c).transpose(0, 2, 3, 1, 4).reshape(b, y, x, d * c)


class ConvBN2D(nn.Module):
    features: int
    stride: int = 1
    bn_axes: tuple = ()

    @nn.compact
    def __call__(self, x, train: bool):
        x = nn.Conv(self.features, (3, 3), (self.stride, self.stride), padding=1, use_bias=False)(x)
        x = nn.BatchNorm(use_running_average=not train, momentum=0.99, epsilon=1e-3)(x)
        return nn.relu(x)


class Neck(nn.Module):
    """OpenPCDet's BaseBEVBackbone in small: a stride-1 and a stride-2 stage, the second
    upsampled back, both concatenated."""

    channels: tuple = (64, 128)
    layers: int = 2

    @nn.compact
    def __call__(self, x, train: bool):
        outs = []
        for s, ch in enumerate(self.channels):
            x = ConvBN2D(ch, stride=1 if s == 0 else 2)(x, train)
            for _ in range(self.layers):
                x = ConvBN2D(ch)(x, train)
            up = x if s == 0 else nn.ConvTranspose(self.channels[0], (2 ** s, 2 ** s), (2 ** s, 2 ** s))(x)
            outs.append(up)
        return jnp.concatenate(outs, axis=-1)


class GroupHead(nn.Module):
    """Heatmap (len(group) channels) and the 10 regression channels of one class group."""

    num_classes: int
    hidden: int = 64

    @nn.compact
    def __call__(self, x, train: bool):
        def branch(out, bias_init=nn.initializers.zeros):
            h = ConvBN2D(self.hidden)(x, train)
            return nn.Conv(out, (3, 3), padding=1, bias_init=bias_init)(h)

        return branch(self.num_classes, nn.initializers.constant(HEATMAP_PRIOR)), branch(REG_DIMS)


class CenterPoint(nn.Module):
    """point_feats, sp (a grid batch of `batch_size` scans), bev_cell (V_4,) -> (list of heatmap
    logits (B, Y, X, n_g), list of regressions (B, Y, X, 10)), one per class group."""

    groups: tuple                 # class groups, e.g. ((0,), (1, 2)): each head's heatmap channels
    grid: tuple                   # (D, Y, X) of the level-4 volume
    batch_size: int = 1
    width: float = 1.0
    neck: tuple = (64, 128)
    compute_dtype: str = "float32"
    head: int = 64                # channels of the shared conv and of each branch's hidden conv

    @nn.compact
    def __call__(self, point_feats, sp, bev_cell, train: bool):
        _, volume = VoxelNet(self.width, compute_dtype=self.compute_dtype, name="backbone")(point_feats, sp, train,
                                                                                             volume=True)
        shape = (self.batch_size,) + tuple(self.grid)
        x = Neck(tuple(self.neck), name="neck")(to_bev(volume, bev_cell, shape), train)
        x = ConvBN2D(self.head, name="shared")(x, train)
        heads = [GroupHead(len(g), self.head, name=f"head_{k}")(x, train) for k, g in enumerate(self.groups)]
        return [h for h, _ in heads], [r for _, r in heads]


def focal_loss(logits, target):
    """CenterNet's Gaussian focal loss (alpha 2, beta 4), summed, normalised by the peaks (target 1)."""
    p = jnp.clip(jax.nn.sigmoid(logits), 1e-4, 1 - 1e-4)
    pos = target >= 1.0
    pos_loss = jnp.where(pos, -jnp.log(p) * (1 - p) ** 2, 0.0).sum()
    neg_loss = jnp.where(pos, 0.0, -jnp.log(1 - p) * p ** 2 * (1 - target) ** 4).sum()
    return (pos_loss + neg_loss) / jnp.maximum(pos.sum(), 1)


def reg_loss(regs, index, group, mask, target, code_weights):
    """Weighted L1 of each object's regression, read at its centre cell from its class group's
    head, averaged over each head's objects and summed over the heads (OpenPCDet's CenterHead
    and CenterPoint: a per-head mean, so every head localises at full weight whatever the number
    of heads). regs: list of (B, Y, X, 10); index (B, M) flat Y * X cell; group (B, M); mask (B, M)."""
    b, y, x, _ = regs[0].shape
    stacked = jnp.stack([r.reshape(b, y * x, REG_DIMS) for r in regs], axis=2)     # (B, YX, G, 10)
    at = jnp.take_along_axis(stacked, index[:, :, None, None], axis=1)               # (B, M, G, 10)
    pred = jnp.take_along_axis(at, group[:, :, None, None], axis=2)[:, :, 0]          # (B, M, 10)
    err = (jnp.abs(pred - target) * jnp.asarray(code_weights)).sum(-1) * mask        # (B, M)
    heads = jax.nn.one_hot(group, len(regs), dtype=err.dtype) * mask[..., None]       # (B, M, G)
    per_head = jnp.einsum("bm,bmg->g", err, heads) / jnp.maximum(heads.sum((0, 1)), 1.0)
    return per_head.sum()


def detection_loss(heatmaps, regs, b, code_weights, groups, loc_weight: float):
    """CenterPoint's loss: focal loss per group heatmap + loc_weight * the weighted L1."""
    hm_loss, start = 0.0, 0
    for h, g in zip(heatmaps, groups):
        hm_loss = hm_loss + focal_loss(h, b.det_heatmap[..., start:start + len(g)])
        start += len(g)
    loc = reg_loss(regs, b.det_index, b.det_group, b.det_mask, b.det_target, code_weights)
    return hm_loss + loc_weight * loc, (hm_loss, loc)
