"""Per-source feature statistics and the normalisation they drive (Eq. 11).

Each prepared item records the count, sum and sum of squares of its point features; a source's
stats.json holds their mean and standard deviation; `FeatureNorm` applies them. The pretraining
loader and every downstream job read features through it, so each source is normalised by its
own statistics (the paper's per-source normalisation of LiDAR features across sensors).
"""
from __future__ import annotations

import dataclasses

import numpy as np


def feature_sums(frame) -> dict:
    """What one item contributes to its source's statistics."""
    f = frame.features.astype(np.float64)
    return {"count": int(f.shape[0]), "sum": f.sum(0).tolist(), "sumsq": (f * f).sum(0).tolist(),
            "names": list(frame.feature_names)}


def combine(sums: list) -> dict:
    """stats.json of a source from its items' feature_sums: names, mean, std (>= 1e-6), points."""
    count, s, ss, names = 0, None, None, None
    for fs in sums:
        count += fs["count"]
        s = np.asarray(fs["sum"]) if s is None else s + fs["sum"]
        ss = np.asarray(fs["sumsq"]) if ss is None else ss + fs["sumsq"]
        names = fs["names"]
    mean = s / max(count, 1)
    std = np.sqrt(np.maximum(ss / max(count, 1) - mean ** 2, 0.0))
    return {"names": names, "mean": mean.tolist(), "std": np.maximum(std, 1e-6).tolist(), "points": count}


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
