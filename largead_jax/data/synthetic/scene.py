"""Procedural street layout: a straight two-lane road with parking strips, sidewalks, a terrain
verge, buildings, trees, poles, signs, parked and moving vehicles, pedestrians and cyclists.

World frame: x along the road, y to the left, z up, ground at z = 0.
Cross-section (|y|): road < 6 (lanes at +-1.75, parking at +-4.8), sidewalk 6..9, terrain 9..13,
buildings from 13 outward. Everything is drawn from one numpy Generator, so a seed fixes it.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from . import classes as C
from .raycast import BOX, CYLINDER, ELLIPSOID, Primitives

ROAD_HALF, SIDEWALK_OUT, TERRAIN_OUT = 6.0, 9.0, 13.0
EGO_LANE_Y = -1.75

# texture kinds used by render.py
PLAIN, WINDOWS, FOLIAGE, CABIN, CLOTH = range(5)


@dataclasses.dataclass
class Scene:
    prims: Primitives
    ego_speed: float     # m/s along +x
    sway: float          # lateral sway amplitude (m), gives a non-trivial yaw in the poses
    seed: int

    def ego_pose(self, t: float, height: float) -> np.ndarray:
        """LiDAR -> world at time t for a sensor mounted `height` above the ground."""
        x = self.ego_speed * t
        y = EGO_LANE_Y + self.sway * np.sin(0.25 * t)
        dy = self.sway * 0.25 * np.cos(0.25 * t)
        yaw = np.arctan2(dy, self.ego_speed)
        pose = np.eye(4)
        c, s = np.cos(yaw), np.sin(yaw)
        pose[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        pose[:3, 3] = (x, y, height)
        return pose


class _Builder:
    def __init__(self, rng):
        self.rng = rng
        self.rows = []
        self.next_inst = 1

    def add(self, center, yaw, half, shape, cls, color, pattern=PLAIN, velocity=(0, 0, 0), inst=0):
        self.rows.append((np.asarray(center, float), float(yaw), np.asarray(half, float), shape, cls, inst,
                          np.asarray(color, float), pattern, np.asarray(velocity, float)))

    def instance(self):
        self.next_inst += 1
        return self.next_inst - 1

    def build(self) -> Primitives:
        cols = list(zip(*self.rows))
        return Primitives(
            center=np.stack(cols[0]), yaw=np.array(cols[1]), half=np.stack(cols[2]),
            shape=np.array(cols[3], np.int64), cls=np.array(cols[4], np.int64), inst=np.array(cols[5], np.int64),
            color=np.stack(cols[6]), pattern=np.array(cols[7], np.int64), velocity=np.stack(cols[8]))


def _vivid(rng):
    base = rng.choice([[180, 30, 30], [30, 60, 160], [220, 220, 225], [25, 25, 28], [150, 150, 155],
                       [40, 110, 60], [200, 160, 40], [110, 20, 30]])
    return np.clip(np.asarray(base) + rng.normal(0, 12, 3), 0, 255)


def _car(b, x, y, heading, speed, cls=C.CAR):
    rng = b.rng
    inst = b.instance()
    vel = (speed * np.cos(heading), speed * np.sin(heading), 0.0)
    col = _vivid(rng)
    if cls == C.CAR:
        L, W = rng.uniform(4.0, 4.9), rng.uniform(1.75, 1.95)
        b.add((x, y, 0.65), heading, (L / 2, W / 2, 0.45), BOX, cls, col, PLAIN, vel, inst)
        b.add((x - 0.2 * np.cos(heading), y - 0.2 * np.sin(heading), 1.35), heading,
              (L * 0.28, W * 0.45, 0.27), BOX, cls, col * 0.6, CABIN, vel, inst)
    else:  # truck: cab + cargo box
        L, W, H = rng.uniform(7.0, 10.0), rng.uniform(2.4, 2.6), rng.uniform(3.0, 3.8)
        fwd = np.array([np.cos(heading), np.sin(heading)])
        cab = np.array([x, y]) + fwd * (L / 2 - 1.0)
        cargo = np.array([x, y]) - fwd * 1.0
        b.add((cab[0], cab[1], 1.4), heading, (1.0, W / 2, 1.1), BOX, cls, col, CABIN, vel, inst)
        b.add((cargo[0], cargo[1], H / 2 + 0.4), heading, (L / 2 - 1.0, W / 2, H / 2), BOX, cls,
              np.clip(rng.normal(200, 30, 3), 0, 255), PLAIN, vel, inst)


def _pedestrian(b, x, y, speed):
    rng = b.rng
    inst = b.instance()
    vel = (speed, 0.0, 0.0)
    h = rng.uniform(1.55, 1.9)
    b.add((x, y, 0.5 * (h - 0.25)), 0.0, (0.24, 0.24, 0.5 * (h - 0.25)), CYLINDER, C.PEDESTRIAN,
          np.clip(rng.normal(90, 50, 3), 0, 255), CLOTH, vel, inst)
    b.add((x, y, h - 0.12), 0.0, (0.11, 0.11, 0.13), ELLIPSOID, C.PEDESTRIAN, (200, 160, 130), PLAIN, vel, inst)


def _cyclist(b, x, y, heading, speed):
    rng = b.rng
    inst = b.instance()
    vel = (speed * np.cos(heading), speed * np.sin(heading), 0.0)
    b.add((x, y, 0.5), heading, (0.85, 0.08, 0.45), BOX, C.CYCLIST, _vivid(rng), PLAIN, vel, inst)
    b.add((x, y, 1.35), heading, (0.22, 0.22, 0.4), CYLINDER, C.CYCLIST,
          np.clip(rng.normal(90, 50, 3), 0, 255), CLOTH, vel, inst)


def make_scene(seed: int, duration: float, ego_speed: float | None = None) -> Scene:
    """A street long enough for `duration` seconds of driving, deterministic in `seed`."""
    rng = np.random.default_rng(seed)
    speed = float(ego_speed if ego_speed is not None else rng.uniform(6.0, 10.0))
    x0, x1 = -90.0, speed * duration + 90.0
    b = _Builder(rng)

    for side in (-1, 1):
        # buildings: a facade line with gaps, each block its own colour and height
        x = x0 + rng.uniform(0, 10)
        while x < x1:
            length = rng.uniform(8, 26)
            depth = rng.uniform(8, 16)
            height = rng.uniform(5, 24)
            yin = TERRAIN_OUT + rng.uniform(0, 3)
            col = np.clip(rng.normal([150, 130, 115], 35), 30, 240)
            b.add((x + length / 2, side * (yin + depth / 2), height / 2), 0.0, (length / 2, depth / 2, height / 2),
                  BOX, C.BUILDING, col, WINDOWS)
            x += length + rng.uniform(1, 12)
        # trees on the verge, bushes between them
        x = x0 + rng.uniform(0, 8)
        while x < x1:
            ty = side * rng.uniform(9.8, 12.2)
            th = rng.uniform(2.0, 3.5)
            b.add((x, ty, th / 2), 0.0, (0.18, 0.18, th / 2), CYLINDER, C.VEGETATION, (90, 65, 40), PLAIN)
            cr = rng.uniform(1.4, 2.6)
            b.add((x, ty, th + cr * 0.8), 0.0, (cr, cr, cr * 0.9), ELLIPSOID, C.VEGETATION,
                  np.clip(rng.normal([50, 115, 45], 12), 0, 255), FOLIAGE)
            if rng.random() < 0.5:
                bx = x + rng.uniform(3, 6)
                r = rng.uniform(0.5, 1.1)
                b.add((bx, side * rng.uniform(10, 12.5), r * 0.6), 0.0, (r * 1.4, r, r * 0.7), ELLIPSOID, C.VEGETATION,
                      np.clip(rng.normal([60, 125, 50], 12), 0, 255), FOLIAGE)
            x += rng.uniform(9, 20)
        # poles, some carrying a sign
        x = x0 + rng.uniform(0, 10)
        while x < x1:
            py = side * 6.45
            ph = rng.uniform(4.5, 8.0)
            b.add((x, py, ph / 2), 0.0, (0.12, 0.12, ph / 2), CYLINDER, C.POLE, (125, 125, 128), PLAIN)
            if rng.random() < 0.45:
                sz = rng.uniform(0.3, 0.45)
                col = rng.choice([[200, 30, 30], [30, 70, 200], [230, 230, 230], [230, 190, 20]])
                b.add((x, py - side * 0.15, min(ph, 3.2) - sz), 0.0, (0.04, sz, sz), BOX, C.SIGN, col, PLAIN)
            x += rng.uniform(14, 30)
        # parked vehicles on the parking strip
        x = x0 + rng.uniform(0, 10)
        while x < x1:
            if rng.random() < 0.65:
                cls = C.TRUCK if rng.random() < 0.12 else C.CAR
                _car(b, x, side * 4.8 + rng.normal(0, 0.1), rng.normal(0, 0.04) + (0 if side < 0 else np.pi), 0.0, cls)
            x += rng.uniform(6, 14)
        # pedestrians on the sidewalk, some standing
        for _ in range(rng.integers(4, 10)):
            walk = rng.choice([0.0, 1.2, -1.3])
            _pedestrian(b, rng.uniform(x0 + 40, x1 - 40), side * rng.uniform(6.9, 8.6), walk)

    # moving traffic: same direction as ego in its lane (kept clear of the ego), oncoming lane
    t_grid = np.linspace(0, duration, 16)
    for _ in range(rng.integers(3, 7)):
        v = speed * rng.uniform(0.7, 1.3)
        xs = rng.uniform(x0 + 30, x1 - 30)
        if np.min(np.abs(xs + (v - speed) * t_grid)) < 9.0:  # never overlap the ego
            continue
        cls = C.TRUCK if rng.random() < 0.2 else C.CAR
        _car(b, xs, EGO_LANE_Y + rng.normal(0, 0.1), 0.0, v, cls)
    for _ in range(rng.integers(3, 8)):
        cls = C.TRUCK if rng.random() < 0.2 else C.CAR
        _car(b, rng.uniform(x0 + 30, x1 + 60), -EGO_LANE_Y + rng.normal(0, 0.1), np.pi, rng.uniform(6, 12), cls)
    for _ in range(rng.integers(1, 4)):
        side = rng.choice([-1, 1])
        heading = 0.0 if side < 0 else np.pi
        _cyclist(b, rng.uniform(x0 + 30, x1 - 30), side * 3.4, heading, rng.uniform(3, 6))

    return Scene(prims=b.build(), ego_speed=speed, sway=float(rng.uniform(0.0, 0.4)), seed=seed)
