"""The frozen 2D teachers: name -> (Flax module, variables, feature channels, stride).

Weights load from local files only: `weights="default"` is the ImageNet EfficientNet-Lite0 that
ships as a PyPI package; a path loads a PyTorch checkpoint through the matching converter;
`"random"` is a random-initialised network of the same architecture (the baseline against which
the value of a pretrained teacher is measured).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from . import efficientnet_lite
from .torch_checkpoint import load_state_dict


def build_teacher(name: str, weights: str = "default", endpoint: str | None = None, seed: int = 0):
    if name == "efficientnet_lite0":
        endpoint = endpoint or "stage5"
        if endpoint not in efficientnet_lite.ENDPOINTS:
            raise ValueError(f"unknown endpoint {endpoint!r}; choose from {sorted(efficientnet_lite.ENDPOINTS)}")
        module = efficientnet_lite.EfficientNetLite0(endpoint=endpoint)
        if weights == "random":
            full = efficientnet_lite.EfficientNetLite0(endpoint="head")
            variables = jax.jit(lambda k: full.init(k, jnp.zeros((1, 64, 64, 3)), logits=True))(jax.random.key(seed))
        else:
            path = efficientnet_lite.default_weights_path() if weights == "default" else weights
            variables = efficientnet_lite.convert_state_dict(load_state_dict(path))
        stride, channels = efficientnet_lite.ENDPOINTS[endpoint]
        return module, variables, channels, stride
    raise ValueError(f"unknown teacher {name!r}; available: efficientnet_lite0")
