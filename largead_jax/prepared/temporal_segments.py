"""Temporal segments (Sec. 4.3): RANSAC ground removal, then HDBSCAN over aggregated frames.

The non-ground points of n+1 consecutive frames are moved into the global frame with their
poses and clustered together, so a static object (and a slow mover) gets one id in every frame
of the group; the index map back to each scan gives per-point ids (-1 = ground or noise).

Clustering runs on the centres of occupied `voxel` cubes (0.15 m by default) rather than on
every point: a 64-beam pair has ~60k non-ground points, and the voxel centres (~3x fewer)
cluster in a fraction of the time with the same segments at this resolution (measured in
experiments/bench_data.py). Each point takes the cluster of its voxel, so the map stays exact.

Library: scikit-learn's HDBSCAN (already a dependency), run through its own building blocks
(KD-tree core distances, Prim's MST, single linkage, excess-of-mass selection) so that the MST's
edges are sorted with a stable sort: voxel centres lie on a grid, so many mutual-reachability
distances tie, and `HDBSCAN.fit` orders tied edges with numpy's default sort, whose tie order
depends on the CPU's SIMD extensions (AVX-512 vs AVX2 vs none gave different segments of one
pair). The plane and pose arithmetic below is written elementwise rather than as BLAS products
for the same reason: a point exactly at a threshold or a voxel face must land on the same side
on every CPU. The `hdbscan` package's Boruvka KD-tree is faster on large clouds, but would be
one more compiled dependency for a step that runs once, offline; bench_data.py prints the time
per pair so a user can judge.
"""
from __future__ import annotations

import dataclasses

import numpy as np
# the pieces of sklearn.cluster.HDBSCAN (pinned version), composed with a stable sort (docstring)
from sklearn.cluster._hdbscan._linkage import make_single_linkage, mst_from_data_matrix
from sklearn.cluster._hdbscan._tree import tree_to_labels
from sklearn.metrics import DistanceMetric
from sklearn.neighbors import NearestNeighbors

from ..defaults import TEMPORAL as T


@dataclasses.dataclass(frozen=True)
class SegmentParams:
    distance: float = T["distance"]            # RANSAC inlier distance to the ground plane, metres
    iterations: int = T["iterations"]          # RANSAC hypotheses
    max_tilt_deg: float = T["max_tilt_deg"]    # a ground plane's normal is within this of vertical
    min_cluster_size: int = T["min_cluster_size"]  # HDBSCAN, in voxels
    min_samples: int = T["min_samples"]
    voxel: float = T["voxel"]                  # clustering resolution, metres (0 = every point)
    frames: int = T["frames"]                  # n + 1 frames aggregated
    max_range: float = T["max_range"]          # > 0: points farther than this are left unsegmented (-1)

    @classmethod
    def from_config(cls, cfg) -> "SegmentParams":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(cfg) - names
        if unknown:
            raise ValueError(f"config.data.temporal: unknown keys {sorted(unknown)} (known: {sorted(names)})")
        return cls(**{k: type(getattr(cls, k))(v) for k, v in cfg.items()})


def ransac_ground(points: np.ndarray, distance: float = T["distance"], iterations: int = T["iterations"],
                  max_tilt_deg: float = T["max_tilt_deg"], seed: int = 0) -> np.ndarray:
    """(N,) bool: points within `distance` of the best near-horizontal plane through 3 points.

    All hypotheses are scored at once on a subsample, the winner is refit by least squares on
    its inliers over every point (one refinement), so the result does not hinge on 3 points."""
    pts = np.asarray(points, np.float64)
    n = len(pts)
    if n < 3:
        return np.zeros(n, bool)
    rng = np.random.default_rng(seed)
    tri = pts[rng.integers(0, n, size=(iterations, 3))]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normal, axis=1)
    ok = norm > 1e-9
    normal = normal / np.maximum(norm, 1e-12)[:, None]
    normal *= np.sign(normal[:, 2:3] + 1e-12)
    ok &= normal[:, 2] >= np.cos(np.deg2rad(max_tilt_deg))
    if not ok.any():
        return np.zeros(n, bool)
    normal, tri = normal[ok], tri[ok]
    offset = -_dot3(tri[:, 0], normal)
    sub = pts[rng.choice(n, size=min(n, 8192), replace=False)]
    score = (np.abs(_dot3(sub[:, None, :], normal[None]) + offset) < distance).sum(0)
    best = int(np.argmax(score))
    inl = np.abs(_dot3(pts, normal[best]) + offset[best]) < distance
    if inl.sum() >= 3:  # least-squares refit z = a x + b y + c on the inliers
        a, b, c = _plane_fit(pts[inl])
        scale = np.sqrt(a * a + b * b + 1.0)
        inl = np.abs((pts[:, 2] - a * pts[:, 0] - b * pts[:, 1]) - c) / scale < distance
    return inl


def _dot3(p, q):
    """Dot products over the last axis of length 3, as three products and two sums (no BLAS)."""
    return p[..., 0] * q[..., 0] + p[..., 1] * q[..., 1] + p[..., 2] * q[..., 2]


def _plane_fit(pts):
    """Least squares z = a x + b y + c: the 3x3 normal equations about the centroid, solved by
    Cramer's rule (the same operations, in the same order, on every CPU)."""
    ctr = pts.mean(0)
    x, y, z = (pts - ctr).T
    sxx, sxy, syy, sxz, syz = (x * x).sum(), (x * y).sum(), (y * y).sum(), (x * z).sum(), (y * z).sum()
    det = sxx * syy - sxy * sxy
    if abs(det) <= 1e-12 * max(sxx * syy, 1e-300):  # collinear inliers: keep the horizontal fit
        a = b = 0.0
    else:
        a = (sxz * syy - syz * sxy) / det
        b = (syz * sxx - sxz * sxy) / det
    return a, b, ctr[2] - a * ctr[0] - b * ctr[1]


def _to_global(points, pose):
    p = points[:, :3].astype(np.float64)
    rot, t = np.asarray(pose, np.float64)[:3, :3], np.asarray(pose, np.float64)[:3, 3]
    return np.stack([_dot3(p, rot[i]) + t[i] for i in range(3)], axis=1)


def temporal_segments(frames, params: SegmentParams = SegmentParams(), seed: int = 0) -> list[np.ndarray]:
    """Per-frame (N_f,) int32 segment ids from clustering the frames' non-ground points together.

    frames: Frames of one sequence (poses LiDAR -> global). Ground (per-frame RANSAC) and HDBSCAN
    noise get -1. Ids are 0..K-1, numbered by first appearance, identical across the frames."""
    if not frames:
        raise ValueError("temporal_segments needs at least one frame")
    keep, glob = [], []
    for k, f in enumerate(frames):
        if f.sequence != frames[0].sequence:
            raise ValueError(f"frames of one group must share a sequence: {frames[0].sequence!r} vs {f.sequence!r}")
        mask = ~ransac_ground(f.points, params.distance, params.iterations, params.max_tilt_deg, seed + k)
        if params.max_range > 0:
            mask &= np.linalg.norm(f.points[:, :2], axis=1) <= params.max_range
        keep.append(mask)
        glob.append(_to_global(f.points[mask], f.pose))
    allp = np.concatenate(glob) if glob else np.zeros((0, 3))
    labels = _cluster(allp, params)
    out, offs = [], 0
    for f, mask, g in zip(frames, keep, glob):
        ids = np.full(f.num_points, -1, np.int32)
        ids[np.flatnonzero(mask)] = labels[offs:offs + len(g)]
        offs += len(g)
        out.append(ids)
    return _renumber(out)


def _cluster(points: np.ndarray, params: SegmentParams) -> np.ndarray:
    if len(points) < params.min_cluster_size:
        return np.full(len(points), -1, np.int32)
    if params.voxel > 0:
        key = np.floor(points / params.voxel).astype(np.int64)
        uniq, inverse = np.unique(key, axis=0, return_inverse=True)
        centres = (uniq + 0.5) * params.voxel
    else:
        centres, inverse = points, np.arange(len(points))
    if len(centres) < params.min_cluster_size:
        return np.full(len(points), -1, np.int32)
    lab = hdbscan_labels(centres, params.min_cluster_size, params.min_samples)
    return lab.astype(np.int32)[np.asarray(inverse).reshape(-1)]


def hdbscan_labels(points: np.ndarray, min_cluster_size: int, min_samples: int) -> np.ndarray:
    """sklearn's `HDBSCAN(min_cluster_size, min_samples).fit_predict(points)` (euclidean, KD-tree,
    excess of mass), with the MST's tied edges kept in Prim's order by a stable sort."""
    x = np.ascontiguousarray(points, np.float64)
    k = min(min_samples, len(x))
    dist, _ = NearestNeighbors(n_neighbors=k, algorithm="kd_tree", leaf_size=40).fit(x).kneighbors(x, k)
    mst = mst_from_data_matrix(x, np.ascontiguousarray(dist[:, -1]), DistanceMetric.get_metric("euclidean"), 1.0)
    mst = mst[np.argsort(mst["distance"], kind="stable")]
    labels, _ = tree_to_labels(make_single_linkage(mst), min_cluster_size, "eom", False, 0.0, None)
    return labels


def _renumber(ids_list):
    """Ids 0..K-1 in order of first appearance over the concatenated frames (deterministic)."""
    cat = np.concatenate(ids_list)
    valid = cat[cat >= 0]
    if valid.size == 0:
        return ids_list
    _, first = np.unique(valid, return_index=True)
    order = np.unique(valid)[np.argsort(first)]
    lut = np.full(int(cat.max()) + 1, -1, np.int32)
    lut[order] = np.arange(len(order), dtype=np.int32)
    return [np.where(i >= 0, lut[np.maximum(i, 0)], -1).astype(np.int32) for i in ids_list]


def purity_coverage(ids: np.ndarray, instances: np.ndarray, min_points: int = 30) -> tuple[float, float]:
    """Against ground-truth instances (> 0 = object): purity = share of segmented object points
    whose segment's majority instance is theirs; coverage = mean over instances with at least
    `min_points` points of the share of their points in their single best segment."""
    obj = instances > 0
    seg = ids >= 0
    both = obj & seg
    if not both.any():
        return 0.0, 0.0
    pairs = np.stack([ids[both], instances[both]], 1)
    uniq, counts = np.unique(pairs, axis=0, return_counts=True)
    # majority instance per segment
    pure = 0
    for s in np.unique(uniq[:, 0]):
        pure += counts[uniq[:, 0] == s].max()
    # best segment per instance
    cov = []
    for inst in np.unique(instances[obj]):
        n = int((instances == inst).sum())
        if n < min_points:
            continue
        m = uniq[:, 1] == inst
        cov.append(counts[m].max() / n if m.any() else 0.0)
    return float(pure / both.sum()), float(np.mean(cov)) if cov else 0.0
