"""The panoptic network: MinkUNet backbone, the semantic head of fine-tuning, and an instance
branch regressing each point's offset (x, y, in metres) to the centre of its instance, as the
offset heads of Panoptic-PolarNet and DS-Net do; the shifted thing points are then grouped
(downstream/panoptic.py)."""
from __future__ import annotations

import flax.linen as nn

from .segmenter import Segmenter, features_and_logits


class PanopticNet(Segmenter):
    @nn.compact
    def __call__(self, point_feats, sp, train: bool):
        """(class logits (P, C), centre offsets (P, 2))."""
        f, logits = features_and_logits(self, point_feats, sp, train)
        h = nn.relu(nn.Dense(f.shape[-1], name="offset_hidden")(f))
        return logits, nn.Dense(2, name="offset")(h)
