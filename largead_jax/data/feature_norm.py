"""Per-source feature normalisation (Eq. 11) with the statistics of the preparation step; the
pretraining loader and every downstream job read features through it."""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class FeatureNorm:
    columns: tuple
    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def from_stats(cls, stats: dict, names, source: str = "") -> "FeatureNorm":
        """stats: a prepared source's stats.json ({"names", "mean", "std"}); names: the model's
        input features (config.model.in_features), in order."""
        missing = [n for n in names if n not in stats["names"]]
        if missing:
            raise ValueError(f"source {source or '?'} has features {stats['names']}, not {missing[0]!r} "
                             f"(config.model.in_features)")
        cols = tuple(stats["names"].index(n) for n in names)
        pick = lambda key: np.asarray(stats[key], np.float64)[list(cols)]  # noqa: E731
        return cls(cols, pick("mean"), pick("std"))

    def __call__(self, features: np.ndarray) -> np.ndarray:
        return ((features[:, list(self.columns)] - self.mean) / self.std).astype(np.float32)


def normalised_features(frame, stats, names) -> np.ndarray:
    """Eq. 11 on one frame's features (columns named `names`)."""
    return FeatureNorm.from_stats(stats, names)(frame.features)
