"""LiDAR scans and camera images of a procedural scene, by ray casting the same primitives.

Both sensors read the same world: ground region by (x, y), primitives by index. Colours carry
per-class palettes, procedural texture (value noise, lane markings, tiles, windows) and Lambert
shading, so colour-based SLIC over-segments objects the way it does on real photographs.
"""
from __future__ import annotations

import numpy as np

from . import classes as C
from .profiles import CameraSpec, LidarProfile
from .raycast import Hits, Primitives, cast
from .scene import CABIN, CLOTH, FOLIAGE, ROAD_HALF, SIDEWALK_OUT, WINDOWS, Scene

SKY_TOP = np.array([80.0, 130.0, 205.0])
SKY_HORIZON = np.array([170.0, 195.0, 225.0])
LIGHT = np.array([0.45, 0.25, 0.86]) / np.linalg.norm([0.45, 0.25, 0.86])
CAMERA_FAR = 160.0


def ground_class(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    ay = np.abs(y)
    return np.where(ay < ROAD_HALF, C.ROAD, np.where(ay < SIDEWALK_OUT, C.SIDEWALK, C.TERRAIN)).astype(np.int64)


def _lane_marking(x, y):
    centre = (np.abs(y) < 0.08) & (np.mod(x, 6.0) < 3.0)
    edge = np.abs(np.abs(y) - 3.45) < 0.07
    return centre | edge


def _noise(p, scale):
    """Deterministic value noise in [0, 1) from the integer cell of p / scale (world-locked)."""
    q = np.floor(p / scale).astype(np.int64)
    h = (q[:, 0] * 73856093) ^ (q[:, 1] * 19349663) ^ (q[:, 2] * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h >> 8) & 0xFFFF).astype(np.float64) / 65536.0


def labels_of(hits: Hits, prims: Primitives, points_world: np.ndarray):
    """Semantic class, instance id and part id (for the simulated VFM) per hit."""
    obj = hits.obj
    is_obj = obj >= 0
    o = np.where(is_obj, obj, 0)
    cls = np.where(is_obj, prims.cls[o], ground_class(points_world[:, 0], points_world[:, 1]))
    inst = np.where(is_obj, prims.inst[o], 0)
    # parts: primitive faces; ground cut into 8 m x 4 m cells per region (SAM over-segments stuff)
    cell = (np.floor(points_world[:, 0] / 8.0).astype(np.int64) + 10000) * 64 + (
        np.floor(points_world[:, 1] / 4.0).astype(np.int64) + 32)
    part = np.where(is_obj, 1000 + o * 8 + hits.face, 10_000_000 + cell)
    miss = obj == -2
    return (np.where(miss, -1, cls), np.where(miss, -1, inst), np.where(miss, -1, part))


# ---------------------------------------------------------------------------------------- LiDAR
def lidar_candidates(prims: Primitives, pose: np.ndarray, profile: LidarProfile):
    """Per primitive, the beam x azimuth rays whose directions can reach its bounding sphere."""
    inv = np.linalg.inv(pose)
    c_s = prims.center @ inv[:3, :3].T + inv[:3, 3]
    rad = prims.radius
    dist = np.linalg.norm(c_s, axis=1)
    dh = np.hypot(c_s[:, 0], c_s[:, 1])
    el = profile.elevations()
    A = profile.azimuth_steps
    step = 2 * np.pi / A
    out = []
    for m in range(len(prims)):
        if dist[m] - rad[m] > profile.max_range:
            out.append(None)
            continue
        if dist[m] <= rad[m] * 1.01:
            out.append(np.arange(profile.beams * A))
            continue
        ec = np.arcsin(c_s[m, 2] / dist[m])
        ew = np.arcsin(min(1.0, rad[m] / dist[m]))
        beams = np.nonzero(np.abs(el - ec) <= ew)[0]
        if len(beams) == 0:
            out.append(None)
            continue
        if dh[m] <= rad[m]:
            az = np.arange(A)
        else:
            ac = np.arctan2(c_s[m, 1], c_s[m, 0])
            aw = np.arcsin(rad[m] / dh[m])
            az = np.arange(int(np.floor((ac - aw) / step)), int(np.ceil((ac + aw) / step)) + 1) % A
        out.append((beams[:, None] * A + az[None, :]).ravel())
    return out


def scan(scene: Scene, profile: LidarProfile, t: float, rng: np.random.Generator):
    """One sweep at time t: points (LiDAR frame), features, labels, instances, pose."""
    pose = scene.ego_pose(t, profile.height)
    prims = scene.prims.at(t)
    dirs_s = profile.ray_dirs()
    dirs_w = dirs_s @ pose[:3, :3].T
    hits = cast(prims, pose[:3, 3], dirs_w, lidar_candidates(prims, pose, profile), profile.max_range)
    world = pose[:3, 3] + dirs_w * np.where(np.isfinite(hits.t), hits.t, 0.0)[:, None]
    cls, inst, _ = labels_of(hits, prims, world)
    cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal, dirs_w))
    refl = C.REFLECTIVITY[np.maximum(cls, 0)].astype(np.float64)
    refl = np.where((cls == C.ROAD) & _lane_marking(world[:, 0], world[:, 1]), 0.8, refl)
    n = len(refl)
    raw = refl * (0.3 + 0.7 * cos_inc) * rng.lognormal(0.0, 0.15, n)
    rng_m = hits.t + rng.normal(0.0, profile.range_noise, n)
    # returns lost: nothing hit, random drop-outs, weak echoes at long range (noise floor)
    floor = 0.015 * (rng_m / profile.max_range) ** 2 * 4.0
    keep = (hits.obj != -2) & (rng.random(n) >= profile.drop_prob) & (raw > floor) & (rng_m > 0.5)
    idx = np.nonzero(keep)[0]
    pts = (dirs_s[idx] * rng_m[idx, None]).astype(np.float32)
    ring = (idx // profile.azimuth_steps).astype(np.float32)
    r = raw[idx]
    if profile.intensity == "uint8":
        feats = [np.clip(np.round(r * 280.0), 0, 255), ring]
    elif profile.intensity == "unit":
        feats = [np.clip(r * 1.1, 0.0, 1.0)]
    else:  # Waymo: unbounded raw intensity with a heavy tail, stored tanh-squashed, + elongation
        heavy = r * 2.0 * rng.pareto(6.0, len(r)).clip(0, 20) + r
        elong = np.clip(0.05 + 0.4 * (1.0 - cos_inc[idx]) + rng.normal(0, 0.03, len(r)), 0.0, 1.0)
        feats = [np.tanh(heavy), elong]
    return pts, np.stack(feats, axis=1).astype(np.float32), cls[idx].astype(np.int32), inst[idx].astype(np.int32), pose


# --------------------------------------------------------------------------------------- camera
_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8)
                   if np.abs(_CORNERS[a] - _CORNERS[b]).sum() == 2])  # the 12 box edges
_NEAR = 0.05


def camera_candidates(prims: Primitives, T_cam_world: np.ndarray, K: np.ndarray, w: int, h: int):
    """Per primitive, the pixel rectangle that its oriented bounding box projects to.

    The box is clipped at the near plane (front corners plus edge crossings), so a building
    that reaches behind the camera still gets a tight rectangle rather than the whole image.
    """
    c, s = np.cos(prims.yaw), np.sin(prims.yaw)
    local = _CORNERS[None] * prims.half[:, None, :]                          # (M, 8, 3)
    world = np.stack([c[:, None] * local[..., 0] - s[:, None] * local[..., 1],
                      s[:, None] * local[..., 0] + c[:, None] * local[..., 1], local[..., 2]], -1)
    world += prims.center[:, None, :]
    cam = world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]                 # (M, 8, 3)
    za, zb = cam[:, _EDGES[:, 0], 2], cam[:, _EDGES[:, 1], 2]
    cross = (za - _NEAR) * (zb - _NEAR) < 0
    frac = np.where(cross, (_NEAR - za) / np.where(cross, zb - za, 1.0), 0.0)
    xing = cam[:, _EDGES[:, 0]] + frac[..., None] * (cam[:, _EDGES[:, 1]] - cam[:, _EDGES[:, 0]])
    pts = np.concatenate([cam, xing], axis=1)                                 # (M, 20, 3)
    ok = np.concatenate([cam[..., 2] >= _NEAR, cross], axis=1)
    z = np.maximum(pts[..., 2], _NEAR)
    u = K[0, 0] * pts[..., 0] / z + K[0, 2]
    v = K[1, 1] * pts[..., 1] / z + K[1, 2]
    u0 = np.where(ok, u, np.inf).min(1)
    u1 = np.where(ok, u, -np.inf).max(1)
    v0 = np.where(ok, v, np.inf).min(1)
    v1 = np.where(ok, v, -np.inf).max(1)
    near_enough = np.linalg.norm(cam, axis=2).min(1) < CAMERA_FAR
    out = []
    for m in range(len(prims)):
        if not (ok[m].any() and near_enough[m]):
            out.append(None)
            continue
        a0, a1 = max(0, int(np.floor(u0[m]))), min(w - 1, int(np.ceil(u1[m])))
        b0, b1 = max(0, int(np.floor(v0[m]))), min(h - 1, int(np.ceil(v1[m])))
        if a0 > a1 or b0 > b1:
            out.append(None)
            continue
        out.append((np.arange(b0, b1 + 1)[:, None] * w + np.arange(a0, a1 + 1)[None, :]).ravel())
    return out


def _surface_colour(hits: Hits, prims: Primitives, world: np.ndarray, cls: np.ndarray) -> np.ndarray:
    obj = hits.obj
    is_obj = obj >= 0
    o = np.where(is_obj, obj, 0)
    col = np.where(is_obj[:, None], prims.color[o], 0.0)
    n1 = _noise(world, 0.35)
    n2 = _noise(world + 17.0, 1.7)
    # ground: asphalt with markings, tiled sidewalk, grassy terrain
    g = ~is_obj
    road = g & (cls == C.ROAD)
    side = g & (cls == C.SIDEWALK)
    terr = g & (cls == C.TERRAIN)
    col[road] = np.array([72.0, 72.0, 78.0]) * (0.85 + 0.3 * n2[road, None])
    mark = road & _lane_marking(world[:, 0], world[:, 1])
    col[mark] = (225.0, 225.0, 215.0)
    tiles = (np.mod(world[:, 0], 1.2) < 0.06) | (np.mod(world[:, 1], 1.2) < 0.06)
    col[side] = np.where(tiles[side, None], (115.0, 112.0, 108.0), (165.0, 160.0, 150.0))
    col[terr] = np.array([95.0, 115.0, 55.0]) * (0.7 + 0.6 * n1[terr, None])
    pat = np.where(is_obj, prims.pattern[o], -1)
    # building windows on vertical faces
    win = is_obj & (pat == WINDOWS) & (np.abs(hits.normal[:, 2]) < 0.5)
    along = np.where(np.abs(hits.normal[:, 0]) > 0.5, world[:, 1], world[:, 0])
    win &= (np.mod(along, 3.0) > 0.8) & (np.mod(along, 3.0) < 2.2) & (np.mod(world[:, 2], 3.2) > 1.0) & (
        np.mod(world[:, 2], 3.2) < 2.4) & (world[:, 2] > 1.0)
    col[win] = (55.0, 70.0, 95.0)
    fol = is_obj & (pat == FOLIAGE)
    col[fol] *= 0.6 + 0.8 * n1[fol, None]
    cab = is_obj & (pat == CABIN) & (np.abs(hits.normal[:, 2]) < 0.5)
    col[cab] = col[cab] * 0.3 + np.array([40.0, 50.0, 60.0]) * 0.7
    cloth = is_obj & (pat == CLOTH) & (world[:, 2] < prims.center[o, 2])
    col[cloth] = col[cloth] * 0.4 + np.array([30.0, 35.0, 60.0]) * 0.6
    col *= (0.9 + 0.2 * n2)[:, None]
    shade = 0.45 + 0.55 * np.clip(hits.normal @ LIGHT, 0.0, 1.0)
    return col * shade[:, None]


def render(scene: Scene, spec: CameraSpec, pose: np.ndarray, t: float, rng: np.random.Generator):
    """Image (H,W,3) uint8 and semantic / instance / part buffers (H,W) int32 (-1 = sky)."""
    w, h = spec.width, spec.height
    K = spec.intrinsics()
    T_world_cam = pose @ spec.T_lidar_cam()
    T_cam_world = np.linalg.inv(T_world_cam)
    prims = scene.prims.at(t)
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(jj.ravel() - K[0, 2]) / K[0, 0], (ii.ravel() - K[1, 2]) / K[1, 1], np.ones(w * h)], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    dirs_w = rays @ T_world_cam[:3, :3].T
    hits = cast(prims, T_world_cam[:3, 3], dirs_w, camera_candidates(prims, T_cam_world, K, w, h), CAMERA_FAR)
    tt = np.where(np.isfinite(hits.t), hits.t, 0.0)
    world = T_world_cam[:3, 3] + dirs_w * tt[:, None]
    cls, inst, part = labels_of(hits, prims, world)
    col = _surface_colour(hits, prims, world, cls)
    up = np.clip(dirs_w[:, 2], 0.0, 1.0)[:, None]
    sky = SKY_HORIZON * (1 - up) + SKY_TOP * up
    haze = 1.0 - np.exp(-tt / 220.0)[:, None]
    col = np.where((hits.obj == -2)[:, None], sky, col * (1 - haze) + SKY_HORIZON * haze)
    col += rng.normal(0.0, 2.5, col.shape)
    img = np.clip(col, 0, 255).astype(np.uint8).reshape(h, w, 3)
    shape = (h, w)
    return img, cls.reshape(shape).astype(np.int32), inst.reshape(shape).astype(np.int32), part.reshape(shape).astype(np.int32), K


# ---------------------------------------------------------------------------------------- boxes
def instance_boxes(prims: Primitives, pose: np.ndarray, instances: np.ndarray):
    """Boxes (data.frame.Boxes) of the thing instances that have points in a scan (`instances`,
    the scan's per-point ids), in the LiDAR frame of `pose`: the tightest box around every
    primitive of the instance, aligned with its first primitive's heading; velocity from the
    primitives' motion, in the LiDAR axes."""
    from ..frame import Boxes

    ids = np.unique(instances[instances > 0])
    pose_yaw = np.arctan2(pose[1, 0], pose[0, 0])
    inv = np.linalg.inv(pose)
    rows = []
    for i in ids:
        sel = np.flatnonzero(prims.inst == i)
        ref = prims.yaw[sel[0]]
        c, s_ = np.cos(ref), np.sin(ref)
        corners = []
        for k in sel:
            ck, sk = np.cos(prims.yaw[k]), np.sin(prims.yaw[k])
            Rk = np.array([[ck, -sk, 0], [sk, ck, 0], [0, 0, 1]])
            corners.append(prims.center[k] + (_CORNERS * prims.half[k]) @ Rk.T)
        local = (np.concatenate(corners) - prims.center[sel[0]]) @ np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])
        lo, hi = local.min(0), local.max(0)
        mid = prims.center[sel[0]] + np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]]) @ ((lo + hi) / 2)
        centre = inv[:3, :3] @ mid + inv[:3, 3]
        v = prims.velocity[sel[0], :2]
        vl = np.array([[np.cos(pose_yaw), np.sin(pose_yaw)], [-np.sin(pose_yaw), np.cos(pose_yaw)]]) @ v
        yaw = (ref - pose_yaw + np.pi) % (2 * np.pi) - np.pi
        attr = C.simulated_attribute(int(prims.cls[sel[0]]), float(np.hypot(*v)))
        rows.append((centre, (hi - lo)[[1, 0, 2]], yaw, vl, prims.cls[sel[0]], i, attr))
    if not rows:
        return Boxes(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    centre, size, yaw, vel, cls, inst, attr = (np.array(x) for x in zip(*rows))
    return Boxes(centre, size, yaw, vel, cls, inst, attr)
