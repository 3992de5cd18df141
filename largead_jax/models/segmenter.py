"""The segmentation network of fine-tuning: MinkUNet backbone + a linear (1x1) classifier per point."""
from __future__ import annotations

import flax.linen as nn

from .backbones import build_backbone


class Segmenter(nn.Module):
    arch: str
    width: float
    num_classes: int
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, point_feats, sp, train: bool):
        f = build_backbone(self.arch, self.width, compute_dtype=self.compute_dtype)(point_feats, sp, train)
        return nn.Dense(self.num_classes, name="head")(f)
