"""The labelled source that the downstream jobs train and evaluate on (config.probe.source, or
the first source), and its label space."""
from __future__ import annotations

from ..data.sources import class_info


def probe_source(config):
    """The config.data.sources entry of the downstream source."""
    name = config.probe.source
    return config.data.sources[name] if name else next(iter(config.data.sources.values()))


def probe_classes(config) -> tuple[tuple, tuple]:
    """(class names with 0 = ignore first, vehicle classes) of the downstream source."""
    src = probe_source(config)
    return class_info(src.name, src.options)
