"""What the downstream helpers read from a job's config, resolved once per job
(`DownstreamSpec.of(config, root)` in jobs.after_prepare): the target source, the backbone's
architecture and batching, the probe's and the fine-tuning's blocks, the seed. The helpers
(probe, features, finetune, pictures) take this record instead of the whole config, so what
each one depends on is named in one place; the job functions keep the config for their own
block (config.detection, config.zeroshot, ...)."""
from __future__ import annotations

import dataclasses

from ml_collections import ConfigDict

from .target import Target


@dataclasses.dataclass(frozen=True, eq=False)
class DownstreamSpec:
    target: Target
    model: ConfigDict         # config.model: architecture, input features, buckets
    probe: ConfigDict         # config.probe: the linear probe's classifier and crops
    finetune: ConfigDict      # config.finetune: the supervised training of every downstream job
    offset_weight: float      # config.panoptic.offset_weight: the panoptic model's offset branch
    seed: int
    restart: bool             # config.restart: a checkpoint of other settings is retrained
    compare_random: bool      # config.downstream.compare_random

    @classmethod
    def of(cls, config, root) -> "DownstreamSpec":
        return cls(Target.of(config, root), config.model, config.probe, config.finetune,
                   float(config.panoptic.offset_weight), int(config.seed), bool(config.restart),
                   bool(config.downstream.compare_random))

    def roster(self, backbones: dict) -> dict:
        """The backbones a downstream job compares: name -> (params, batch_stats) as given, then
        "random_init" -> None (each job draws its own random initialisation) when
        compare_random, or when none is given."""
        out = dict(backbones)
        if self.compare_random or not out:
            out.setdefault("random_init", None)
        return out
