"""The frozen 2D teachers: name -> (Flax module, variables, feature channels, stride).

Weights load from local files only: `weights="default"` is the ImageNet EfficientNet-Lite0 that
ships as a PyPI package; a path loads a PyTorch checkpoint through the matching converter;
`"random"` is a random-initialised network of the same architecture (the baseline against which
the value of a pretrained teacher is measured).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from . import efficientnet_lite, resnet, vit
from .torch_checkpoint import load_state_dict

TEACHERS = ("efficientnet_lite0", "resnet50", "dinov2_vits14", "dinov2_vitb14", "dinov2_vitl14")


def build_teacher(name: str, weights: str = "default", endpoint: str | None = None, seed: int = 0):
    if name == "efficientnet_lite0":
        endpoint = endpoint or "stage5"
        if endpoint not in efficientnet_lite.ENDPOINTS:
            raise ValueError(f"unknown endpoint {endpoint!r}; choose from {sorted(efficientnet_lite.ENDPOINTS)}")
        module = efficientnet_lite.EfficientNetLite0(endpoint=endpoint)
        if weights == "random":
            variables = _random_init(efficientnet_lite.EfficientNetLite0(endpoint="head"), seed)
        else:
            path = efficientnet_lite.default_weights_path() if weights == "default" else weights
            variables = efficientnet_lite.convert_state_dict(load_state_dict(path))
        stride, channels = efficientnet_lite.ENDPOINTS[endpoint]
        return module, variables, channels, stride
    if name == "resnet50":
        endpoint = endpoint or "layer3"
        if endpoint not in resnet.ENDPOINTS:
            raise ValueError(f"unknown endpoint {endpoint!r}; choose from {sorted(resnet.ENDPOINTS)}")
        module = resnet.ResNet50(endpoint=endpoint)
        if weights == "random":
            variables = _random_init(resnet.ResNet50(), seed)
        else:
            variables = resnet.convert_state_dict(load_state_dict(_local_path(name, weights)))
        stride, channels = resnet.ENDPOINTS[endpoint]
        return module, variables, channels, stride
    if name.startswith("dinov2_"):
        arch = name.split("_", 1)[1]
        if arch not in vit.ARCHS:
            raise ValueError(f"unknown DINOv2 model {name!r}")
        module = vit.DinoV2(arch)
        if weights == "random":
            variables = jax.jit(lambda k: module.init(k, jnp.zeros((1, 28, 28, 3))))(jax.random.key(seed))
        else:
            variables = vit.convert_state_dict(load_state_dict(_local_path(name, weights)), arch)
        return module, variables, vit.ARCHS[arch][0], vit.PATCH
    raise ValueError(f"unknown teacher {name!r}; available: {', '.join(TEACHERS)}")


def _random_init(classifier, seed):
    """Variables of the whole network (classifier head included, so every layer exists)."""
    return jax.jit(lambda k: classifier.init(k, jnp.zeros((1, 64, 64, 3)), logits=True))(jax.random.key(seed))


def _local_path(name, weights):
    if weights in ("default", "", None):
        raise ValueError(f"teacher {name} has no bundled weights: set config.teacher.weights to the local path of "
                         f"the official PyTorch checkpoint (nothing is downloaded), or to 'random'")
    return weights
