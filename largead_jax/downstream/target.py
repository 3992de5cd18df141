"""The labelled source that the downstream jobs train and evaluate on (config.probe.source, or
the first source), resolved once per job: `Target.of(config, root)` gives its prepared train
and val splits, the train split's feature statistics and its label space."""
from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

from ..data.sources import class_info, thing_classes
from ..prepared.cache import PreparedSource


def probe_source(config):
    """The config.data.sources entry of the downstream source."""
    name = config.probe.source
    return config.data.sources[name] if name else next(iter(config.data.sources.values()))


def probe_classes(config) -> tuple[tuple, tuple]:
    """(class names with 0 = ignore first, vehicle classes) of the downstream source."""
    src = probe_source(config)
    return class_info(src.name, src.options)


@dataclasses.dataclass(frozen=True)
class Target:
    name: str                 # the source's name, e.g. "synthetic:nuscenes_like", "nuscenes"
    options: dict             # its reader options (a KITTI label map changes the label space)
    root: Path                # the prepared dataset
    class_names: tuple        # 0 = ignore first
    vehicles: tuple           # vehicle classes (the incomplete-echo corruption)
    things: tuple             # countable classes (panoptic instances, detection boxes)
    in_features: tuple        # the point features the backbone reads (config.model.in_features)
    entry: object = None      # its config.data.sources entry (the raw data's root, for Robo3D's sets)

    @classmethod
    def of(cls, config, root) -> "Target":
        src = probe_source(config)
        names, vehicles = class_info(src.name, src.options)
        return cls(src.name, dict(src.options), Path(root), tuple(names), tuple(vehicles),
                   thing_classes(src.name, src.options), tuple(config.model.in_features), src)

    @functools.cached_property
    def train(self) -> PreparedSource:
        return PreparedSource(self.root, "train", self.name)

    @functools.cached_property
    def val(self) -> PreparedSource:
        return PreparedSource(self.root, "val", self.name)

    @functools.cached_property
    def stats(self) -> dict:
        """Feature statistics of the train split (Eq. 11's normalisation, train and val alike)."""
        return self.train.stats()

