"""The segmentation network of fine-tuning: MinkUNet backbone + a linear (1x1) classifier per point."""
from __future__ import annotations

import flax.linen as nn

from .backbones import build_backbone


def features_and_logits(net, point_feats, sp, train: bool):
    """Per-point backbone features and class logits, as submodules "backbone" and "head" of the
    calling network (called inside its compact __call__, so the names are the network's own)."""
    f = build_backbone(net.arch, net.width, compute_dtype=net.compute_dtype)(point_feats, sp, train)
    return f, nn.Dense(net.num_classes, name="head")(f)


class Segmenter(nn.Module):
    arch: str
    width: float
    num_classes: int
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, point_feats, sp, train: bool):
        return features_and_logits(self, point_feats, sp, train)[1]
