"""Class-balanced grouping and sampling of training scans (CBGS, Zhu et al. 2019), as
OpenPCDet's nuScenes loader resamples its infos (BALANCED_RESAMPLING): every scan is listed
once per detected class it holds; class c's share of that list is d_c; from class c's scans
int(n_c / (K d_c)) are drawn with replacement, K the number of classes, so that every class
ends with about the same number of scans. Classes without a scan are left out (OpenPCDet would
divide by zero)."""
from __future__ import annotations

import numpy as np


def cbgs_indices(classes_per_scan, class_ids, rng) -> np.ndarray:
    """The resampled training list (indices into classes_per_scan, a list of the detected class
    ids each scan holds); class_ids: the detected classes."""
    by_class = {c: [i for i, cs in enumerate(classes_per_scan) if c in set(int(x) for x in cs)] for c in class_ids}
    by_class = {c: v for c, v in by_class.items() if v}
    total = sum(len(v) for v in by_class.values())
    if not total:
        raise ValueError("CBGS: no training scan holds a box of a detected class")
    frac = 1.0 / len(class_ids)
    out = []
    for c, scans in by_class.items():
        ratio = frac / (len(scans) / total)
        out += rng.choice(scans, int(len(scans) * ratio)).tolist()
    return np.asarray(out, np.int64)
