"""The pretraining network: MinkUNet backbone + point head, and the image head over the frozen
teacher's features (Sec. 3.3).

Point head H_wp: linear to D, L2-normalised. Image head H_wi: 1x1 conv to D, bilinear upsampling
to the image resolution, L2-normalised.
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from .backbones import build_backbone


def l2_normalize(x, eps=1e-6):
    """x / |x|, with a gradient that stays finite at x = 0 (padding rows are exactly zero)."""
    sq = jnp.sum(x * x, axis=-1, keepdims=True)
    return x * jax.lax.rsqrt(jnp.maximum(sq, eps * eps))


class PretrainNet(nn.Module):
    arch: str = "minkunet34"
    width: float = 1.0
    embed_dim: int = 64
    bn_axes: tuple = ()
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, point_feats, sp, teacher_feats, image_hw, train: bool):
        """(point embeddings (P, D), pixel embeddings (N, H, W, D)), both unit length."""
        f = build_backbone(self.arch, self.width, self.bn_axes, self.compute_dtype)(point_feats, sp, train)
        points = l2_normalize(nn.Dense(self.embed_dim, name="point_head")(f))
        t = nn.Dense(self.embed_dim, name="image_head")(teacher_feats)     # 1x1 conv
        n = t.shape[0]
        t = jax.image.resize(t, (n, image_hw[0], image_hw[1], self.embed_dim), "bilinear")
        return points, l2_normalize(t)
