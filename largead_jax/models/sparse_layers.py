"""Flax (Linen) modules over padded sparse tensors.

Linen rather than NNX: the train step is a plain pure function of (params, batch_stats), which
is what jit with donation, NamedSharding and orbax all take directly; NNX would be split back
into exactly that at the jit boundary anyway.

A sparse level is a (capacity, C) feature array plus its voxel mask and kernel maps, all read
from the batch's `SparseInput` (sparse/batch.py): `voxel_mask[l]`, `sub[l]`, `down[l]`.
"""
from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from ..sparse.batch import SparseInput
from ..sparse.ops import conv, masked_moments


class SparseConv(nn.Module):
    """A sparse conv over one kernel map: 27 offsets (3x3x3 submanifold) or 8 (k2 s2 / transposed)."""

    features: int
    kernel_volume: int = 27
    compute_dtype: str = "float32"
    use_bias: bool = False  # spconv's bias=True convs (OpenPCDet's residual blocks)

    @nn.compact
    def __call__(self, x, m, num_out: int, transposed: bool = False, centre_mask=None):
        cin = x.shape[-1]
        std = math.sqrt(2.0 / (self.kernel_volume * cin))  # He init over the true fan-in
        w = self.param("kernel", lambda k, s: std * jax.random.normal(k, s), (self.kernel_volume, cin, self.features))
        y = conv(x, w.astype(x.dtype), m, num_out, transposed, centre_mask, compute_dtype=self.compute_dtype)
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros, (self.features,)).astype(y.dtype)
        return y


class MaskedBatchNorm(nn.Module):
    """Batch norm whose statistics use the valid rows only; padding rows come out zero.

    `use_running_average=True` (evaluation, or the frozen statistics of linear probing) uses the
    running statistics in the `batch_stats` collection.
    """

    momentum: float = 0.9
    epsilon: float = 1e-5
    axis_names: tuple = ()  # shard axes whose rows share the statistics (synchronised BN)

    @nn.compact
    def __call__(self, x, mask, use_running_average: bool):
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,))
        bias = self.param("bias", nn.initializers.zeros, (c,))
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
        if use_running_average:
            mean, var = ra_mean.value, ra_var.value
        else:
            # bf16 activations get fp32 statistics; fp64 (the tests' x64 checks) keeps its own
            mean, var = masked_moments(x.astype(jnp.promote_types(x.dtype, jnp.float32)), mask, self.axis_names)
            if not self.is_initializing():
                ra_mean.value = self.momentum * ra_mean.value + (1 - self.momentum) * mean
                ra_var.value = self.momentum * ra_var.value + (1 - self.momentum) * var
        y = (x - mean) * jax.lax.rsqrt(var + self.epsilon) * scale + bias
        return jnp.where(mask[:, None], y, 0).astype(x.dtype)


class ConvBNReLU(nn.Module):
    features: int
    kind: str = "sub"     # "sub" (3x3x3 at `level`), "down" (level -> level+1), "up" (level+1 -> level)
    relu: bool = True
    bn_axes: tuple = ()
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x, sp: SparseInput, level: int, train: bool):
        if self.kind == "sub":
            m, out_level, kv = sp.sub[level], level, 27
        elif self.kind == "down":
            m, out_level, kv = sp.down[level], level + 1, 8
        elif self.kind == "up":  # transposed conv reuses the strided map, reversed
            m, out_level, kv = sp.down[level], level, 8
        else:
            raise ValueError(self.kind)
        mask = sp.voxel_mask[out_level]
        centre = mask if self.kind == "sub" else None  # blocked maps leave the centre to a dense matmul
        y = SparseConv(self.features, kv, self.compute_dtype)(x, m, mask.shape[0], self.kind == "up", centre)
        y = MaskedBatchNorm(axis_names=self.bn_axes)(y, mask, not train)
        return nn.relu(y) if self.relu else y


class BasicBlock(nn.Module):
    """Residual block of two 3x3x3 submanifold convs (MinkowskiEngine's BasicBlock)."""

    features: int
    bn_axes: tuple = ()
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x, sp: SparseInput, level: int, train: bool):
        mask = sp.voxel_mask[level]
        cd = self.compute_dtype
        y = ConvBNReLU(self.features, bn_axes=self.bn_axes, compute_dtype=cd)(x, sp, level, train)
        y = ConvBNReLU(self.features, relu=False, bn_axes=self.bn_axes, compute_dtype=cd)(y, sp, level, train)
        if x.shape[-1] != self.features:  # 1x1 projection shortcut
            x = nn.Dense(self.features, use_bias=False)(x)
            x = MaskedBatchNorm(axis_names=self.bn_axes)(x, mask, not train)
        return nn.relu(y + x)
