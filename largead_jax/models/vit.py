"""DINOv2 ViT-S/14, ViT-B/14, ViT-L/14 in Flax, and the converter from the official checkpoints
(`cls_token`, `pos_embed`, `patch_embed.proj.weight`, `blocks.N.norm1.weight`,
`blocks.N.attn.qkv.weight`, `blocks.N.ls1.gamma`, ..., `norm.weight`; block_chunks=0).

Output: the final-normed patch tokens (DINOv2's `x_norm_patchtokens`) as a (B, H/14, W/14, D)
map, stride 14. Position embeddings are resized like DINOv2 does (torch bicubic, A = -0.75,
scale factor (n + 0.1) / sqrt(N)), so features match at any input size that is a multiple of 14.
"""
from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from .efficientnet_lite import IMAGENET_MEAN, IMAGENET_STD

ARCHS = {"vits14": (384, 12, 6), "vitb14": (768, 12, 12), "vitl14": (1024, 24, 16)}
PATCH = 14


def _cubic(x, a=-0.75):
    x = np.abs(x)
    return np.where(x <= 1, ((a + 2) * x - (a + 3)) * x * x + 1,
                    np.where(x < 2, ((a * x - 5 * a) * x + 8 * a) * x - 4 * a, 0.0))


def torch_bicubic_matrix(n_in: int, n_out: int, scale: float) -> np.ndarray:
    """(n_out, n_in) weights of torch's bicubic upsampling (align_corners=False, given scale)."""
    m = np.zeros((n_out, n_in))
    for o in range(n_out):
        src = (o + 0.5) / scale - 0.5
        f = math.floor(src)
        t = src - f
        for k in range(-1, 3):
            m[o, min(max(f + k, 0), n_in - 1)] += _cubic(k - t)
    return m


def resize_pos_embed(pos: np.ndarray, rows: int, cols: int, offset: float = 0.1) -> jnp.ndarray:
    """A (1, 1 + N, D) table's grid resized bicubically to rows x cols at scale (n + offset) / sqrt(N):
    DINOv2's interpolate_pos_encoding with offset 0.1, a resize to a given size (CLIP) with 0."""
    n = pos.shape[1] - 1
    side = int(math.sqrt(n))
    if rows * cols == n and rows == cols:
        return pos
    grid = pos[0, 1:].reshape(side, side, -1)
    mr = torch_bicubic_matrix(side, rows, (rows + offset) / side)
    mc = torch_bicubic_matrix(side, cols, (cols + offset) / side)
    g = jnp.einsum("rs,sc...->rc...", jnp.asarray(mr, grid.dtype), grid)
    g = jnp.einsum("kc,rcd->rkd", jnp.asarray(mc, grid.dtype), g)
    return jnp.concatenate([pos[:, :1], g.reshape(1, rows * cols, -1)], axis=1)


class _Block(nn.Module):
    dim: int
    heads: int

    @nn.compact
    def __call__(self, x):
        h = nn.LayerNorm(epsilon=1e-6, name="norm1")(x)
        b, t, d = h.shape
        qkv = nn.Dense(3 * d, name="qkv")(h).reshape(b, t, 3, self.heads, d // self.heads)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        att = jax.nn.softmax(jnp.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(d // self.heads), axis=-1)
        h = jnp.einsum("bhqk,bkhd->bqhd", att, v).reshape(b, t, d)
        h = nn.Dense(d, name="proj")(h)
        x = x + self.param("ls1", nn.initializers.ones, (d,)) * h
        h = nn.LayerNorm(epsilon=1e-6, name="norm2")(x)
        h = nn.Dense(d, name="fc2")(jax.nn.gelu(nn.Dense(4 * d, name="fc1")(h), approximate=False))
        return x + self.param("ls2", nn.initializers.ones, (d,)) * h


class DinoV2(nn.Module):
    """images (B, H, W, 3) RGB 0..255, H and W multiples of 14 -> (B, H/14, W/14, D)."""

    arch: str = "vits14"
    pos_grid: int = 37  # the checkpoints' 518 x 518 training grid

    @nn.compact
    def __call__(self, images):
        dim, depth, heads = ARCHS[self.arch]
        x = (jnp.asarray(images, jnp.float32) - IMAGENET_MEAN) / IMAGENET_STD
        B, H, W, _ = x.shape
        if H % PATCH or W % PATCH:
            raise ValueError(f"DINOv2 needs image sides divisible by {PATCH}, got {H}x{W}")
        x = nn.Conv(dim, (PATCH, PATCH), (PATCH, PATCH), padding="VALID", name="patch_embed")(x)
        rows, cols = x.shape[1], x.shape[2]
        x = x.reshape(B, rows * cols, dim)
        cls = self.param("cls_token", nn.initializers.zeros, (1, 1, dim))
        pos = self.param("pos_embed", nn.initializers.normal(0.02), (1, 1 + self.pos_grid ** 2, dim))
        x = jnp.concatenate([jnp.broadcast_to(cls, (B, 1, dim)), x], axis=1) + resize_pos_embed(pos, rows, cols)
        for i in range(depth):
            x = _Block(dim, heads, name=f"blocks_{i}")(x)
        x = nn.LayerNorm(epsilon=1e-6, name="norm")(x)
        return x[:, 1:].reshape(B, rows, cols, dim)


def convert_state_dict(sd: dict, arch: str) -> dict:
    dim, depth, heads = ARCHS[arch]
    try:
        p = {"cls_token": sd["cls_token"], "pos_embed": sd["pos_embed"],
             "patch_embed": {"kernel": np.transpose(sd["patch_embed.proj.weight"], (2, 3, 1, 0)),
                             "bias": sd["patch_embed.proj.bias"]},
             "norm": {"scale": sd["norm.weight"], "bias": sd["norm.bias"]}}
        for i in range(depth):
            s = f"blocks.{i}."
            lin = lambda n: {"kernel": sd[s + n + ".weight"].T, "bias": sd[s + n + ".bias"]}  # noqa: E731
            p[f"blocks_{i}"] = {"norm1": {"scale": sd[s + "norm1.weight"], "bias": sd[s + "norm1.bias"]},
                                "norm2": {"scale": sd[s + "norm2.weight"], "bias": sd[s + "norm2.bias"]},
                                "qkv": lin("attn.qkv"), "proj": lin("attn.proj"), "fc1": lin("mlp.fc1"),
                                "fc2": lin("mlp.fc2"), "ls1": sd[s + "ls1.gamma"], "ls2": sd[s + "ls2.gamma"]}
    except KeyError as e:
        raise ValueError(f"state dict is not a DINOv2 {arch}: missing {e}") from None
    if p["cls_token"].shape[-1] != dim:
        raise ValueError(f"state dict has width {p['cls_token'].shape[-1]}, {arch} has {dim}")
    return {"params": jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), p)}
