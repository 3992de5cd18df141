"""The frozen 2D teachers: name -> (Flax module, variables, feature channels, stride).

Weights load from local files only: `weights="default"` is the ImageNet EfficientNet-Lite0 that
ships as a PyPI package; a path loads a PyTorch checkpoint through the matching converter;
`"random"` is a random-initialised network of the same architecture (the baseline against which
the value of a pretrained teacher is measured).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from . import clip, efficientnet_lite, resnet, vit
from .torch_checkpoint import load_state_dict

# CNN teachers: (module class, endpoints, default endpoint, converter, bundled weights or None)
_CNNS = {
    "efficientnet_lite0": (efficientnet_lite.EfficientNetLite0, efficientnet_lite.ENDPOINTS, "stage5",
                           efficientnet_lite.convert_state_dict, efficientnet_lite.default_weights_path),
    "resnet50": (resnet.ResNet50, resnet.ENDPOINTS, "layer3", resnet.convert_state_dict, None),
}
# CLIP ViT-B/16 with dense MaskCLIP features (models/clip.py): OpenAI's weights (QuickGELU), or
# open_clip's LAION ones (GELU); the architecture is read off the weights file
_CLIPS = {"clip_vitb16": "quick_gelu", "openclip_vitb16": "gelu"}
CLIP_VITB16 = clip.VisualArch(width=768, layers=12, patch=16, grid=14, mlp=3072, embed=512)
TEACHERS = tuple(_CNNS) + tuple(f"dinov2_{a}" for a in vit.ARCHS) + tuple(_CLIPS)


def build_teacher(name: str, weights: str = "default", endpoint: str | None = None, seed: int = 0):
    if name in _CNNS:
        cls, endpoints, default_endpoint, convert, bundled = _CNNS[name]
        endpoint = endpoint or default_endpoint
        if endpoint not in endpoints:
            raise ValueError(f"unknown endpoint {endpoint!r} for {name}; choose from {sorted(endpoints)}")
        if weights == "random":  # the whole classifier, so that every layer has variables
            variables = jax.jit(lambda k: cls().init(k, jnp.zeros((1, 64, 64, 3)), logits=True))(jax.random.key(seed))
        else:
            path = bundled() if (weights == "default" and bundled is not None) else _local_path(name, weights)
            variables = convert(load_state_dict(path))
        stride, channels = endpoints[endpoint]
        return cls(endpoint=endpoint), variables, channels, stride
    if name.startswith("dinov2_") and name.split("_", 1)[1] in vit.ARCHS:
        arch = name.split("_", 1)[1]
        module = vit.DinoV2(arch)
        if weights == "random":
            variables = jax.jit(lambda k: module.init(k, jnp.zeros((1, 28, 28, 3))))(jax.random.key(seed))
        else:
            variables = vit.convert_state_dict(load_state_dict(_local_path(name, weights)), arch)
        return module, variables, vit.ARCHS[arch][0], vit.PATCH
    if name in _CLIPS:
        if weights == "random":
            module = clip.ClipVisual(CLIP_VITB16, _CLIPS[name])
            return module, jax.jit(lambda k: module.init(k, jnp.zeros((1, 32, 32, 3))))(jax.random.key(seed)), 512, 16
        model = clip.load_clip(_local_path(name, weights), _CLIPS[name])
        return model.visual, model.visual_vars, model.embed, model.stride
    raise ValueError(f"unknown teacher {name!r}; available: {', '.join(TEACHERS)}")


def teacher_stride(name: str, endpoint: str | None = None) -> int:
    """Output stride of a teacher's endpoint, without loading weights."""
    if name in _CNNS:
        _, endpoints, default_endpoint, _, _ = _CNNS[name]
        return int(endpoints[endpoint or default_endpoint][0])
    if name.startswith("dinov2_"):
        return int(vit.PATCH)
    if name in _CLIPS:
        return CLIP_VITB16.patch
    raise ValueError(f"unknown teacher {name!r}; available: {', '.join(TEACHERS)}")


def _local_path(name, weights):
    if weights in ("default", "", None):
        raise ValueError(f"teacher {name} has no bundled weights: set config.teacher.weights to the local path of "
                         f"the official PyTorch checkpoint (nothing is downloaded), or to 'random'")
    return weights
