"""Ray casting against analytic primitives (oriented boxes, ellipsoids, upright cylinders)
and a ground plane. One routine serves the LiDAR and the cameras, so both see the same world.

Rays are tested only against the primitives whose bounding sphere they can reach: the caller
passes, per primitive, the indices of candidate rays (an azimuth/elevation window for the
LiDAR, a pixel rectangle for a camera). That keeps a frame well under a second in numpy.
"""
from __future__ import annotations

import dataclasses

import numpy as np

BOX, ELLIPSOID, CYLINDER = 0, 1, 2
_EPS = 1e-4


@dataclasses.dataclass
class Primitives:
    """M primitives, world frame. Moving ones follow center + velocity * time."""

    center: np.ndarray    # (M, 3)
    yaw: np.ndarray       # (M,)
    half: np.ndarray      # (M, 3) half extents (cylinder: radius, radius, half height)
    shape: np.ndarray     # (M,) BOX | ELLIPSOID | CYLINDER
    cls: np.ndarray       # (M,) semantic class
    inst: np.ndarray      # (M,) instance id, 0 for stuff
    color: np.ndarray     # (M, 3) float base colour 0..255
    pattern: np.ndarray   # (M,) texture kind (see render.py)
    velocity: np.ndarray  # (M, 3) m/s

    @property
    def radius(self) -> np.ndarray:
        h = self.half
        r = np.linalg.norm(h, axis=1)
        r = np.where(self.shape == ELLIPSOID, h.max(axis=1), r)
        return np.where(self.shape == CYLINDER, np.hypot(h[:, 0], h[:, 2]), r)

    def at(self, t: float) -> "Primitives":
        return dataclasses.replace(self, center=self.center + self.velocity * t)

    def __len__(self) -> int:
        return int(self.center.shape[0])


@dataclasses.dataclass
class Hits:
    t: np.ndarray        # (R,) distance along unit ray, inf where nothing was hit
    obj: np.ndarray      # (R,) primitive index, -1 for ground, -2 for nothing
    normal: np.ndarray   # (R, 3) world-frame unit normal
    face: np.ndarray     # (R,) face / part index within the primitive


def _intersect_one(kind, ol, dl):
    """Nearest entry of rays o + t d (local, scaled so the primitive is the unit shape)."""
    n = dl.shape[0]
    normal = np.zeros((n, 3))
    if kind == BOX:
        safe = np.where(np.abs(dl) < 1e-12, 1e-12, dl)
        t1 = (-1.0 - ol) / safe
        t2 = (1.0 - ol) / safe
        tn = np.minimum(t1, t2)
        tf = np.maximum(t1, t2)
        axis = np.argmax(tn, axis=1)
        tnear = tn[np.arange(n), axis]
        hit = (tnear <= tf.min(axis=1)) & (tnear > _EPS)
        sign = -np.sign(dl[np.arange(n), axis])
        normal[np.arange(n), axis] = sign
        face = axis * 2 + (sign > 0)
        return tnear, hit, normal, face
    if kind == ELLIPSOID:
        a = np.einsum("ij,ij->i", dl, dl)
        b = dl @ ol
        c = ol @ ol - 1.0
        disc = b * b - a * c
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        hit = (disc >= 0) & (t > _EPS)
        p = ol + np.where(hit, t, 0.0)[:, None] * dl
        face = (p[:, 0] > 0) * 4 + (p[:, 1] > 0) * 2 + (p[:, 2] > 0)
        return t, hit, p, face
    # upright cylinder: unit disc in xy, |z| <= 1
    a = dl[:, 0] ** 2 + dl[:, 1] ** 2
    b = dl[:, 0] * ol[0] + dl[:, 1] * ol[1]
    c = ol[0] ** 2 + ol[1] ** 2 - 1.0
    disc = b * b - a * c
    sq = np.sqrt(np.maximum(disc, 0.0))
    parallel = a < 1e-12
    a_safe = np.where(parallel, 1.0, a)
    ts_in = np.where(parallel, np.where(c <= 0, -np.inf, np.inf), (-b - sq) / a_safe)
    ts_out = np.where(parallel, np.where(c <= 0, np.inf, -np.inf), (-b + sq) / a_safe)
    ts_in = np.where(disc < 0, np.inf, ts_in)
    dz = np.where(np.abs(dl[:, 2]) < 1e-12, 1e-12, dl[:, 2])
    tz1, tz2 = (-1.0 - ol[2]) / dz, (1.0 - ol[2]) / dz
    tz_in, tz_out = np.minimum(tz1, tz2), np.maximum(tz1, tz2)
    side = ts_in >= tz_in
    t = np.maximum(ts_in, tz_in)
    hit = (t <= np.minimum(ts_out, tz_out)) & (t > _EPS) & np.isfinite(t)
    p = ol + np.where(hit, t, 0.0)[:, None] * dl
    normal[:, 0] = np.where(side, p[:, 0], 0.0)
    normal[:, 1] = np.where(side, p[:, 1], 0.0)
    normal[:, 2] = np.where(side, 0.0, -np.sign(dl[:, 2]))
    face = np.where(side, 0, np.where(dl[:, 2] < 0, 1, 2))
    return t, hit, normal, face


def cast(prims: Primitives, origin: np.ndarray, dirs: np.ndarray, candidates, max_range: float,
         ground_z: float = 0.0) -> Hits:
    """Nearest hit of unit rays `origin + t * dirs` (world frame) within max_range.

    candidates: list (one entry per primitive) of ray-index arrays, or None to skip it.
    """
    r = dirs.shape[0]
    best = np.full(r, np.inf)
    obj = np.full(r, -2, np.int64)
    normal = np.zeros((r, 3))
    face = np.zeros(r, np.int64)
    # Ground plane first: every downward ray.
    down = dirs[:, 2] < -1e-9
    tg = np.where(down, (ground_z - origin[2]) / np.where(down, dirs[:, 2], -1.0), np.inf)
    g = tg < max_range
    best[g] = tg[g]
    obj[g] = -1
    normal[g] = (0.0, 0.0, 1.0)
    for m, idx in enumerate(candidates):
        if idx is None or len(idx) == 0:
            continue
        c, s = np.cos(prims.yaw[m]), np.sin(prims.yaw[m])
        half = prims.half[m]
        rel = origin - prims.center[m]
        ol = np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2]]) / half
        d = dirs[idx]
        dl = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1) / half
        t, hit, nl, fc = _intersect_one(int(prims.shape[m]), ol, dl)
        better = hit & (t < best[idx]) & (t < max_range)
        if not better.any():
            continue
        sel = idx[better]
        best[sel] = t[better]
        obj[sel] = m
        face[sel] = fc[better]
        n_loc = nl[better] / half  # gradient of the scaled shape
        nw = np.stack([c * n_loc[:, 0] - s * n_loc[:, 1], s * n_loc[:, 0] + c * n_loc[:, 1], n_loc[:, 2]], axis=1)
        normal[sel] = nw / np.maximum(np.linalg.norm(nw, axis=1, keepdims=True), 1e-12)
    return Hits(best, obj, normal, face)
