"""CLIP ViT image and text towers in Flax (the OpenAI / open_clip layout), and their converter.

The image tower gives *dense* features in the joint image-text space, MaskCLIP's reading (Zhou
et al., ECCV 2022): the last block's attention is replaced by its value path (each token keeps
its own value, out-projected; the residual and the MLP stay), then ln_post and the visual
projection are applied to every patch token instead of the class token alone: (B, H/p, W/p, E).
`pooled=True` gives CLIP's own image embedding (the class token), which proves the converter
against `encode_image`. The text tower is CLIP's: causal transformer, ln_final, the features
at the end-of-text token, text_projection.

Architectures are read off the state dict as OpenAI's build_model does (width from conv1,
layers by counting blocks, 64-wide heads), so ViT-B/16, ViT-L/14 and smaller test models load
alike. Weights: an open_clip / OpenAI state dict (`.pt`, `.bin`: torch_checkpoint.py) or an
open_clip `.safetensors` file (safetensors_file.py), read locally; nothing is downloaded.
OpenAI's weights use QuickGELU, open_clip's LAION ones GELU: `activation` says which.
"""
from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ..common.errors import ExpectedError
from .vit import resize_pos_embed

# CLIP's image normalisation (its preprocessing transform), for RGB 0..255
CLIP_MEAN = np.array([0.48145466, 0.4578275, 0.40821073], np.float32) * 255
CLIP_STD = np.array([0.26862954, 0.26130258, 0.27577711], np.float32) * 255
HEAD_WIDTH = 64
ACTIVATIONS = ("quick_gelu", "gelu")


class ClipWeightsError(ExpectedError, ValueError):
    pass


def _act(name):
    if name == "quick_gelu":
        return lambda x: x * jax.nn.sigmoid(1.702 * x)
    return lambda x: jax.nn.gelu(x, approximate=False)


class _Block(nn.Module):
    """CLIP's residual attention block (pre-norm, fused q/k/v projection)."""
    heads: int
    mlp: int
    activation: str

    @nn.compact
    def __call__(self, x, mask=None, value_only: bool = False):
        b, t, d = x.shape
        h = nn.LayerNorm(epsilon=1e-5, name="ln_1")(x)
        qkv = nn.Dense(3 * d, name="in_proj")(h).reshape(b, t, 3, self.heads, d // self.heads)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        if value_only:  # MaskCLIP: no mixing between tokens in the last block
            a = v.reshape(b, t, d)
        else:
            s = jnp.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(d // self.heads)
            if mask is not None:
                s = s + mask
            a = jnp.einsum("bhqk,bkhd->bqhd", jax.nn.softmax(s, axis=-1), v).reshape(b, t, d)
        x = x + nn.Dense(d, name="out_proj")(a)
        h = nn.LayerNorm(epsilon=1e-5, name="ln_2")(x)
        h = nn.Dense(d, name="c_proj")(_act(self.activation)(nn.Dense(self.mlp, name="c_fc")(h)))
        return x + h


@dataclasses.dataclass(frozen=True)
class VisualArch:
    width: int
    layers: int
    patch: int
    grid: int        # the checkpoint's position grid (14 for ViT-B/16 at 224)
    mlp: int
    embed: int


@dataclasses.dataclass(frozen=True)
class TextArch:
    width: int
    layers: int
    context: int
    vocab: int
    mlp: int
    embed: int


class ClipVisual(nn.Module):
    """images (B, H, W, 3) RGB 0..255, sides multiples of the patch -> dense (B, H/p, W/p, E),
    or with pooled=True CLIP's image embedding (B, E)."""
    arch: VisualArch
    activation: str = "quick_gelu"
    pooled: bool = False

    @nn.compact
    def __call__(self, images):
        a = self.arch
        x = (jnp.asarray(images, jnp.float32) - CLIP_MEAN) / CLIP_STD
        B, H, W, _ = x.shape
        if H % a.patch or W % a.patch:
            raise ValueError(f"CLIP ViT needs image sides divisible by {a.patch}, got {H}x{W}")
        x = nn.Conv(a.width, (a.patch, a.patch), (a.patch, a.patch), padding="VALID", use_bias=False, name="conv1")(x)
        rows, cols = x.shape[1], x.shape[2]
        x = x.reshape(B, rows * cols, a.width)
        cls = self.param("class_embedding", nn.initializers.normal(0.02), (a.width,))
        pos = self.param("positional_embedding", nn.initializers.normal(0.02), (1 + a.grid ** 2, a.width))
        # position grid resized as MaskCLIP does (bicubic to the token grid, align_corners=False)
        pos = resize_pos_embed(pos[None], rows, cols, offset=0.0)[0]
        x = jnp.concatenate([jnp.broadcast_to(cls, (B, 1, a.width)), x], axis=1) + pos
        x = nn.LayerNorm(epsilon=1e-5, name="ln_pre")(x)
        for i in range(a.layers):
            last = i == a.layers - 1 and not self.pooled
            x = _Block(a.width // HEAD_WIDTH, a.mlp, self.activation, name=f"resblocks_{i}")(x, value_only=last)
        proj = self.param("proj", nn.initializers.normal(a.width ** -0.5), (a.width, a.embed))
        if self.pooled:
            return nn.LayerNorm(epsilon=1e-5, name="ln_post")(x[:, 0]) @ proj
        x = nn.LayerNorm(epsilon=1e-5, name="ln_post")(x[:, 1:]) @ proj
        return x.reshape(B, rows, cols, a.embed)


class ClipText(nn.Module):
    """tokens (B, context) int32 (clip_tokenizer.py) -> text embeddings (B, E), unnormalised."""
    arch: TextArch
    activation: str = "quick_gelu"

    @nn.compact
    def __call__(self, tokens):
        a = self.arch
        x = nn.Embed(a.vocab, a.width, name="token_embedding")(tokens)
        x = x + self.param("positional_embedding", nn.initializers.normal(0.01), (a.context, a.width))
        t = tokens.shape[1]
        causal = jnp.where(jnp.tril(jnp.ones((t, t), bool)), 0.0, -jnp.inf)
        for i in range(a.layers):
            x = _Block(a.width // HEAD_WIDTH, a.mlp, self.activation, name=f"resblocks_{i}")(x, mask=causal)
        x = nn.LayerNorm(epsilon=1e-5, name="ln_final")(x)
        eot = x[jnp.arange(x.shape[0]), jnp.argmax(tokens, axis=-1)]  # the end-of-text token has the largest id
        return eot @ self.param("text_projection", nn.initializers.normal(a.width ** -0.5), (a.width, a.embed))


# ------------------------------------------------------------------------------- conversion
def _count_blocks(sd, prefix) -> int:
    pat = re.compile(re.escape(prefix) + r"resblocks\.(\d+)\.attn\.in_proj_weight$")
    return len({m.group(1) for k in sd for m in [pat.match(k)] if m})


def architectures(sd: dict, path="state dict") -> tuple[VisualArch, TextArch]:
    """The towers' shapes, read off the state dict (OpenAI build_model's rules)."""
    if "visual.conv1.weight" not in sd:
        hint = " (a ResNet CLIP: only the ViT towers are supported)" if "visual.layer1.0.conv1.weight" in sd else ""
        raise ClipWeightsError(f"{path}: not a CLIP ViT state dict, no visual.conv1.weight{hint}")
    try:
        w = sd["visual.conv1.weight"]
        grid = int(round(math.sqrt(sd["visual.positional_embedding"].shape[0] - 1)))
        vis = VisualArch(int(w.shape[0]), _count_blocks(sd, "visual.transformer."), int(w.shape[-1]), grid,
                         int(sd["visual.transformer.resblocks.0.mlp.c_fc.weight"].shape[0]),
                         int(sd["visual.proj"].shape[1]))
        txt = TextArch(int(sd["ln_final.weight"].shape[0]), _count_blocks(sd, "transformer."),
                       int(sd["positional_embedding"].shape[0]), int(sd["token_embedding.weight"].shape[0]),
                       int(sd["transformer.resblocks.0.mlp.c_fc.weight"].shape[0]), int(sd["text_projection"].shape[1]))
    except KeyError as e:
        raise ClipWeightsError(f"{path}: CLIP state dict lacks {e}") from None
    return vis, txt


def _blocks(sd, prefix, layers, path) -> dict:
    out = {}
    for i in range(layers):
        s = f"{prefix}resblocks.{i}."
        lin = lambda n: {"kernel": sd[s + n + ".weight"].T, "bias": sd[s + n + ".bias"]}  # noqa: E731
        ln = lambda n: {"scale": sd[s + n + ".weight"], "bias": sd[s + n + ".bias"]}  # noqa: E731
        try:
            out[f"resblocks_{i}"] = {"ln_1": ln("ln_1"), "ln_2": ln("ln_2"), "out_proj": lin("attn.out_proj"),
                                     "in_proj": {"kernel": sd[s + "attn.in_proj_weight"].T,
                                                 "bias": sd[s + "attn.in_proj_bias"]},
                                     "c_fc": lin("mlp.c_fc"), "c_proj": lin("mlp.c_proj")}
        except KeyError as e:
            raise ClipWeightsError(f"{path}: CLIP block {s} lacks {e} (layer scale or other variants are not "
                                   "supported)") from None
    return out


def convert_state_dict(sd: dict, path="state dict") -> tuple[VisualArch, TextArch, dict, dict]:
    """(visual arch, text arch, visual variables, text variables) of an open_clip / OpenAI state dict."""
    sd = {k[len("module."):] if k.startswith("module.") else k: np.asarray(v, np.float32) for k, v in sd.items()}
    vis, txt = architectures(sd, path)
    ln = lambda n: {"scale": sd[n + ".weight"], "bias": sd[n + ".bias"]}  # noqa: E731
    visual = {"conv1": {"kernel": np.transpose(sd["visual.conv1.weight"], (2, 3, 1, 0))},
              "class_embedding": sd["visual.class_embedding"], "positional_embedding": sd["visual.positional_embedding"],
              "ln_pre": ln("visual.ln_pre"), "ln_post": ln("visual.ln_post"), "proj": sd["visual.proj"],
              **_blocks(sd, "visual.transformer.", vis.layers, path)}
    text = {"token_embedding": {"embedding": sd["token_embedding.weight"]},
            "positional_embedding": sd["positional_embedding"], "ln_final": ln("ln_final"),
            "text_projection": sd["text_projection"], **_blocks(sd, "transformer.", txt.layers, path)}
    as_jax = lambda p: {"params": jax.tree_util.tree_map(jnp.asarray, p)}  # noqa: E731
    return vis, txt, as_jax(visual), as_jax(text)


def read_weights(path) -> dict:
    """The state dict of a local CLIP checkpoint: .safetensors, or a torch .pt / .bin / .pth."""
    from .safetensors_file import read_safetensors
    from .torch_checkpoint import load_state_dict

    p = Path(path)
    if not p.is_file():
        raise ClipWeightsError(f"{p}: no such CLIP checkpoint file (weights are read locally, nothing is downloaded)")
    return read_safetensors(p) if p.suffix == ".safetensors" else load_state_dict(p)


@dataclasses.dataclass
class Clip:
    """A loaded CLIP: dense image tower and text tower with their variables."""
    visual: ClipVisual
    visual_vars: dict
    text: ClipText
    text_vars: dict

    @property
    def embed(self) -> int:
        return self.visual.arch.embed

    @property
    def stride(self) -> int:
        return self.visual.arch.patch


def load_clip(path, activation: str = "quick_gelu") -> Clip:
    if activation not in ACTIVATIONS:
        raise ClipWeightsError(f"CLIP activation {activation!r}: choose from {ACTIVATIONS} (OpenAI weights use "
                               "quick_gelu, open_clip's LAION weights gelu)")
    vis, txt, vv, tv = convert_state_dict(read_weights(path), str(path))
    return Clip(ClipVisual(vis, activation), vv, ClipText(txt, activation), tv)
