"""The panoptic network: MinkUNet backbone, the semantic head of fine-tuning, and an instance
branch regressing each point's offset (x, y, in metres) to the centre of its instance, as the
offset heads of Panoptic-PolarNet and DS-Net do; the shifted thing points are then grouped
(downstream/panoptic.py)."""
from __future__ import annotations

import flax.linen as nn

from .backbones import build_backbone


class PanopticNet(nn.Module):
    arch: str
    width: float
    num_classes: int
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, point_feats, sp, train: bool):
        """(class logits (P, C), centre offsets (P, 2))."""
        f = build_backbone(self.arch, self.width, compute_dtype=self.compute_dtype)(point_feats, sp, train)
        logits = nn.Dense(self.num_classes, name="head")(f)
        h = nn.relu(nn.Dense(f.shape[-1], name="offset_hidden")(f))
        return logits, nn.Dense(2, name="offset")(h)
