"""LiDAR augmentation and cropping of one scan, shared by pretraining and fine-tuning.

Augmentation: a random rotation about z, a flip of y, a global scaling (the usual MinkUNet /
SLidR recipe). Cropping keeps at most `cap` points, so a batch fits its capacity; the number of
points removed is returned so the caller can count it. Three crops:
- "random": a uniform random subsample. Cheap, but it thins the scan: a network trained on it
  sees about a third of the neighbours per voxel that a full scan has at evaluation (its batch
  statistics do not transfer);
- "spatial": the `cap` points nearest (in the ground plane) to a centre: a given one (the
  pretraining loader places one centre in the world frame for both frames of a temporal pair),
  else a random point drawn among `candidates` (e.g. the points that a camera sees) when there
  are any: a contiguous region at the scan's own density;
- "outer": the `cap` points farthest (in the ground plane) from a centre, by default the sensor
  (the pretraining loader puts it at frame t's sensor, in the world frame, for both frames of a
  pair): the region outside a disk, at the scan's own density. It drops the dense rings near the
  sensor, mostly ground, and keeps the objects around them, so the two frames of a temporal pair
  keep most of the segments they share (measured in experiments/measure_pair_crops.py).
"""
from __future__ import annotations

import numpy as np


def augment_points(points, rng, rotate=True, flip=True, scale=(0.95, 1.05)):
    p = points.astype(np.float64)
    if rotate:
        a = rng.uniform(0, 2 * np.pi)
        c, s = np.cos(a), np.sin(a)
        p = p @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    if flip and rng.random() < 0.5:
        p[:, 1] = -p[:, 1]
    if scale is not None:
        p = p * rng.uniform(*scale)
    return p.astype(np.float32)


def augment_from_config(points, rng, aug):
    """augment_points with the switches of a config's `augment` block."""
    return augment_points(points, rng, aug.rotate, aug.flip, tuple(aug.scale) if aug.scale else None)


CROPS = ("random", "spatial", "outer")
REGION_CROPS = ("spatial", "outer")  # crops that keep a region around / outside a centre


def crop_indices(points: np.ndarray, cap: int, rng, mode: str = "random", candidates=None,
                 centre=None) -> np.ndarray | None:
    """Sorted indices of the points to keep when a scan exceeds cap > 0 points, else None.
    centre: the spatial / outer crop's (x, y), in the coordinates of `points` (default: drawn /
    the origin, i.e. the sensor)."""
    n = len(points)
    if not cap or n <= cap:
        return None
    if mode == "random":
        return np.sort(rng.choice(n, cap, replace=False))
    if mode in REGION_CROPS:
        if centre is None and mode == "outer":
            centre = np.zeros(2)
        elif centre is None:
            pool = np.flatnonzero(candidates) if candidates is not None and np.any(candidates) else np.arange(n)
            centre = points[pool[rng.integers(len(pool))], :2]
        d = ((points[:, :2] - centre) ** 2).sum(1)
        return np.sort(np.argpartition(d if mode == "spatial" else -d, cap - 1)[:cap])
    raise ValueError(f"unknown crop {mode!r}; choose from {CROPS}")


def crop(arrays: dict, cap: int, rng, mode: str = "random", points=None, candidates=None,
         centre=None) -> tuple[dict, int]:
    """(arrays with their first axis cropped to `cap` rows, rows removed); arrays share their
    first axis (points, features, per-point ids); `points` (default arrays["points"]) place the
    spatial crop."""
    pts = arrays["points"] if points is None else points
    keep = crop_indices(pts, cap, rng, mode, candidates, centre)
    if keep is None:
        return arrays, 0
    return {k: v[keep] for k, v in arrays.items()}, len(pts) - len(keep)
