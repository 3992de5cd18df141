"""ResNet-50 (torchvision layout: stride on the 3x3 conv of each bottleneck) in Flax, and its
converter from a torchvision state dict (`conv1`, `layer1.0.conv1`, `...downsample.0`, `fc`).

Endpoints: "layer2" (stride 8, 512 ch), "layer3" (stride 16, 1024), "layer4" (stride 32, 2048).
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from .efficientnet_lite import IMAGENET_MEAN, IMAGENET_STD

LAYERS = (3, 4, 6, 3)
WIDTHS = (64, 128, 256, 512)
ENDPOINTS = {"layer1": (4, 256), "layer2": (8, 512), "layer3": (16, 1024), "layer4": (32, 2048)}


class _ConvBN(nn.Module):
    features: int
    kernel: int
    stride: int = 1
    act: bool = True

    @nn.compact
    def __call__(self, x):
        p = self.kernel // 2
        x = nn.Conv(self.features, (self.kernel,) * 2, (self.stride,) * 2, padding=[(p, p), (p, p)], use_bias=False,
                    name="conv")(x)
        x = nn.BatchNorm(use_running_average=True, epsilon=1e-5, name="bn")(x)
        return nn.relu(x) if self.act else x


class _Bottleneck(nn.Module):
    width: int
    stride: int
    project: bool

    @nn.compact
    def __call__(self, x):
        h = _ConvBN(self.width, 1, name="c1")(x)
        h = _ConvBN(self.width, 3, self.stride, name="c2")(h)
        h = _ConvBN(self.width * 4, 1, act=False, name="c3")(h)
        if self.project:
            x = _ConvBN(self.width * 4, 1, self.stride, act=False, name="down")(x)
        return nn.relu(h + x)


class ResNet50(nn.Module):
    """images (B, H, W, 3) RGB 0..255 -> features at `endpoint` (or ImageNet logits)."""

    endpoint: str = "layer3"

    @nn.compact
    def __call__(self, images, logits: bool = False):
        x = (jnp.asarray(images, jnp.float32) - IMAGENET_MEAN) / IMAGENET_STD
        x = _ConvBN(64, 7, 2, name="stem")(x)
        x = nn.max_pool(x, (3, 3), (2, 2), padding=[(1, 1), (1, 1)])
        for li, (n, w) in enumerate(zip(LAYERS, WIDTHS), start=1):
            for b in range(n):
                stride = 2 if (b == 0 and li > 1) else 1
                x = _Bottleneck(w, stride, b == 0, name=f"layer{li}_{b}")(x)
            if f"layer{li}" == self.endpoint and not logits:
                return x
        return nn.Dense(1000, name="fc")(x.mean(axis=(1, 2)))


def convert_state_dict(sd: dict) -> dict:
    params, stats, used = {}, {}, set()

    def conv_bn(conv, bn):
        used.update({conv + ".weight", bn + ".weight", bn + ".bias", bn + ".running_mean", bn + ".running_var",
                     bn + ".num_batches_tracked"})
        return ({"conv": {"kernel": np.transpose(sd[conv + ".weight"], (2, 3, 1, 0))},
                 "bn": {"scale": sd[bn + ".weight"], "bias": sd[bn + ".bias"]}},
                {"bn": {"mean": sd[bn + ".running_mean"], "var": sd[bn + ".running_var"]}})

    try:
        params["stem"], stats["stem"] = conv_bn("conv1", "bn1")
        for li, n in enumerate(LAYERS, start=1):
            for b in range(n):
                src, dst = f"layer{li}.{b}", f"layer{li}_{b}"
                p, s = {}, {}
                for k in (1, 2, 3):
                    p[f"c{k}"], s[f"c{k}"] = conv_bn(f"{src}.conv{k}", f"{src}.bn{k}")
                if b == 0:
                    p["down"], s["down"] = conv_bn(f"{src}.downsample.0", f"{src}.downsample.1")
                params[dst], stats[dst] = p, s
        params["fc"] = {"kernel": sd["fc.weight"].T, "bias": sd["fc.bias"]}
        used.update({"fc.weight", "fc.bias"})
    except KeyError as e:
        raise ValueError(f"state dict is not a torchvision ResNet-50: missing {e}") from None
    left = set(sd) - {k for k in used}
    left = {k for k in left if not k.endswith("num_batches_tracked")}
    if left:
        raise ValueError(f"state dict has entries the ResNet-50 converter does not know: {sorted(left)[:5]}")
    to_j = lambda t: jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), t)  # noqa: E731
    return {"params": to_j(params), "batch_stats": to_j(stats)}
