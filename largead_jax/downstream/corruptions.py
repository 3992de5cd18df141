"""The eight LiDAR corruptions of Robo3D (nuScenes-C / SemanticKITTI-C), on a `Frame`.

Each corruption is a pure numpy function `(frame, level, rng, info) -> Frame` with three levels
(0 light, 1 moderate, 2 heavy; the parameters of Robo3D's released corruption scripts, in the
tables below). Labels stay aligned with the points that remain; a point whose position is made
up by the corruption (fog / snow scatter, crosstalk) gets the ignore label 0. Intensities are handled relative to the frame's own range (99th
percentile), so sources with 0..255, 0..1 or tanh intensities are treated alike. Where a
corruption needs the ring index and the source has no "ring" feature, it is derived from the
elevation angle (`ring_index`). `corrupt(frame, name, level, seed=ROBO3D_SEED)` (1205, Robo3D's) is the entry point.

The physics are simplified, on purpose and in the open:
- fog (Hahner et al.): a hard return at range R is attenuated by exp(-2 beta R); the fog itself
  returns a soft echo at a distance drawn from the mean free path 1/(2 beta); the stronger of the
  two is kept, and a return under the noise floor is lost.
- wet ground: ground points (RANSAC plane) lose reflectivity to a water film of thickness w,
  more at grazing incidence, exp(-0.2 w / sin(grazing)); returns under the noise floor vanish.
- snow: particles intercept a beam with probability 1 - exp(-lambda R), lambda proportional to
  snowfall / terminal velocity; an intercepted beam returns from the particle (uniform along the
  ray); the others are attenuated and may fall under the noise floor.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..data.frame import Frame
from ..defaults import ROBO3D_SEED
from ..prepared.temporal_segments import ransac_ground

LEVELS = ("light", "moderate", "heavy")
IGNORE = 0
NOISE_FLOOR = 0.005          # relative intensity under which a return is lost
FOG_SOFT = 0.01              # peak relative power of the fog's own echo
WET_K = 0.2                  # water-film attenuation per mm at normal incidence
FOG_BETA = (0.008, 0.05, 0.2)
WET_WATER_MM = (0.2, 1.0, 1.2)
SNOW = ((0.5, 2.0), (1.0, 1.6), (2.5, 1.6))      # (snowfall mm/h, terminal velocity m/s)
SNOW_K = 0.01                # interception rate per metre per (mm/h / m/s)
MOTION_SIGMA = (0.04, 0.08, 0.10)
BEAMS_DROPPED_OF_32 = (8, 16, 24)
CROSSTALK_FRACTION = (0.006, 0.008, 0.01)
CROSSTALK_SIGMA = 3.0
ECHO_DROP = (0.75, 0.85, 0.95)
CROSS_SENSOR_STEP = (4, 2, 1.33)


@dataclasses.dataclass(frozen=True)
class SourceInfo:
    """What some corruptions need to know about the source."""
    vehicle_classes: tuple = ()   # incomplete echo drops these
    num_beams: int = 0            # 0: count the rings found


def ring_index(frame: Frame, gap_deg: float = 0.1) -> np.ndarray:
    """(N,) int ring per point: the "ring" feature when the source has one, else beams found as
    runs of elevation angles separated by more than `gap_deg` (lowest beam = ring 0)."""
    if "ring" in frame.feature_names:
        return np.round(frame.features[:, frame.feature_names.index("ring")]).astype(np.int64)
    p = frame.points.astype(np.float64)
    elev = np.degrees(np.arctan2(p[:, 2], np.linalg.norm(p[:, :2], axis=1)))
    order = np.argsort(elev)
    jumps = np.diff(elev[order]) > gap_deg
    ring = np.empty(len(p), np.int64)
    ring[order] = np.concatenate([[0], np.cumsum(jumps)]) if len(p) else []
    return ring


def _level(level) -> int:
    if isinstance(level, str):
        if level not in LEVELS:
            raise ValueError(f"unknown severity {level!r}; choose from {LEVELS}")
        return LEVELS.index(level)
    if level not in (0, 1, 2):
        raise ValueError(f"severity must be 0, 1, 2 or one of {LEVELS}, got {level!r}")
    return int(level)


def _subset(frame: Frame, keep: np.ndarray) -> Frame:
    return dataclasses.replace(frame, points=frame.points[keep], features=frame.features[keep],
                               labels=None if frame.labels is None else frame.labels[keep],
                               instances=None if frame.instances is None else frame.instances[keep])


def _with(frame: Frame, points=None, intensity=None, made_up=None, keep=None) -> Frame:
    """A copy with new positions / intensities; `made_up` points get the ignore label."""
    pts = frame.points if points is None else points
    feats = frame.features.copy()
    if intensity is not None:
        feats[:, 0] = intensity
    labels = None if frame.labels is None else frame.labels.copy()
    inst = None if frame.instances is None else frame.instances.copy()
    if made_up is not None:
        if labels is not None:
            labels[made_up] = IGNORE
        if inst is not None:
            inst[made_up] = 0
    out = dataclasses.replace(frame, points=pts.astype(np.float32), features=feats, labels=labels, instances=inst)
    return out if keep is None else _subset(out, keep)


def _relative_intensity(frame: Frame):
    i = frame.features[:, 0].astype(np.float64)
    scale = max(float(np.percentile(i, 99)) if len(i) else 1.0, 1e-6)
    return np.clip(i / scale, 0.0, 1.0), scale


def fog(frame: Frame, level, rng, info=SourceInfo()) -> Frame:
    beta = FOG_BETA[_level(level)]
    p = frame.points.astype(np.float64)
    r = np.linalg.norm(p, axis=1)
    rho, scale = _relative_intensity(frame)
    hard = rho * np.exp(-2 * beta * r)
    r_soft = rng.exponential(1.0 / (2 * beta), len(r))
    # the fog echoes only where the scatter happens before the beam meets its target
    soft = np.where(r_soft < r, FOG_SOFT * (1 - np.exp(-2 * beta * r_soft)) * rng.uniform(0.5, 1.0, len(r)), 0.0)
    use_soft = soft > hard
    power = np.where(use_soft, soft, hard)
    new_r = np.where(use_soft, r_soft, r)
    pts = np.where(use_soft[:, None], p * (new_r / np.maximum(r, 1e-9))[:, None], p)  # hard returns stay put
    return _with(frame, pts, power * scale, made_up=use_soft, keep=power >= NOISE_FLOOR)


def wet_ground(frame: Frame, level, rng, info=SourceInfo()) -> Frame:
    w = WET_WATER_MM[_level(level)]
    ground = ransac_ground(frame.points, seed=int(rng.integers(1 << 31)))
    p = frame.points.astype(np.float64)
    r = np.linalg.norm(p, axis=1)
    sin_g = np.abs(p[:, 2]) / np.maximum(r, 1e-9)
    rho, scale = _relative_intensity(frame)
    att = np.where(ground, np.exp(-WET_K * w / np.maximum(sin_g, 1e-3)), 1.0)
    new = rho * att
    keep = ~ground | (new >= NOISE_FLOOR)
    return _with(frame, intensity=np.where(ground, new * scale, frame.features[:, 0]), keep=keep)


def snow(frame: Frame, level, rng, info=SourceInfo()) -> Frame:
    rate, velocity = SNOW[_level(level)]
    lam = SNOW_K * rate / velocity
    p = frame.points.astype(np.float64)
    r = np.linalg.norm(p, axis=1)
    hit = rng.random(len(r)) < 1 - np.exp(-lam * r)
    r_flake = rng.uniform(np.minimum(1.0, r), np.maximum(r, 1.0))
    rho, scale = _relative_intensity(frame)
    flake_power = rng.uniform(0.05, 0.3, len(r))
    power = np.where(hit, flake_power, rho * np.exp(-2 * lam * r))
    pts = np.where(hit[:, None], p * (r_flake / np.maximum(r, 1e-9))[:, None], p)
    return _with(frame, pts, power * scale, made_up=hit, keep=hit | (power >= NOISE_FLOOR))


def motion_blur(frame: Frame, level, rng, info=SourceInfo()) -> Frame:
    """Ego motion during the sweep: one global shift plus per-point jitter, both N(0, sigma)."""
    s = MOTION_SIGMA[_level(level)]
    pts = frame.points.astype(np.float64) + rng.normal(0, s, (1, 3)) + rng.normal(0, s, frame.points.shape)
    return _with(frame, pts)


def _drop_rings(frame: Frame, drop: np.ndarray) -> Frame:
    return _subset(frame, ~np.isin(ring_index(frame), drop))


def _beam_count(frame: Frame, info: SourceInfo) -> int:
    return int(info.num_beams) or int(ring_index(frame).max()) + 1


def beam_missing(frame: Frame, level, rng, info=SourceInfo()) -> Frame:
    """Whole beams dropped: 8 / 16 / 24 of 32 (the same fractions of any beam count)."""
    beams = _beam_count(frame, info)
    n = int(round(BEAMS_DROPPED_OF_32[_level(level)] / 32 * beams))
    return _drop_rings(frame, rng.choice(beams, size=n, replace=False))


def crosstalk(frame: Frame, level, rng, info=SourceInfo()) -> Frame:
    """A fraction of points displaced by N(0, 1) * 3 in x, y, z and intensity (other sensors'
    pulses): their positions are made up, so their labels become ignore."""
    frac = CROSSTALK_FRACTION[_level(level)]
    n = len(frame.points)
    pick = rng.choice(n, size=int(round(frac * n)), replace=False)
    pts = frame.points.astype(np.float64).copy()
    pts[pick] += rng.normal(0, 1, (len(pick), 3)) * CROSSTALK_SIGMA
    rho, scale = _relative_intensity(frame)
    inten = frame.features[:, 0].astype(np.float64).copy()
    inten[pick] = np.clip(rho[pick] + rng.normal(0, 1, len(pick)) * CROSSTALK_SIGMA / 10, 0, 1) * scale
    made = np.zeros(n, bool)
    made[pick] = True
    return _with(frame, pts, inten, made_up=made)


def incomplete_echo(frame: Frame, level, rng, info=SourceInfo()) -> Frame:
    """Dark, specular vehicle paint returns nothing: drop 75 / 85 / 95% of vehicle points."""
    if frame.labels is None:
        raise ValueError(f"frame {frame.sequence}/{frame.index}: incomplete echo needs labels to find vehicles")
    if not info.vehicle_classes:
        raise ValueError("incomplete echo needs SourceInfo.vehicle_classes")
    veh = np.isin(frame.labels, info.vehicle_classes)
    drop = veh & (rng.random(len(veh)) < ECHO_DROP[_level(level)])
    return _subset(frame, ~drop)


def cross_sensor(frame: Frame, level, rng, info=SourceInfo()) -> Frame:
    """A sparser sensor: drop beams arange(1, B, step) (step 4 / 2 / 1.33), then every 2nd point."""
    beams = _beam_count(frame, info)
    drop = np.unique(np.arange(1, beams, CROSS_SENSOR_STEP[_level(level)]).astype(np.int64))
    out = _drop_rings(frame, drop)
    return _subset(out, np.arange(len(out.points)) % 2 == 0)


CORRUPTIONS = {"fog": fog, "wet_ground": wet_ground, "snow": snow, "motion_blur": motion_blur,
               "beam_missing": beam_missing, "crosstalk": crosstalk, "incomplete_echo": incomplete_echo,
               "cross_sensor": cross_sensor}


def corrupt(frame: Frame, name: str, level, seed: int = ROBO3D_SEED, info: SourceInfo = SourceInfo()) -> Frame:
    """`frame` under corruption `name` at `level`; deterministic in (seed, frame, name, level)."""
    if name not in CORRUPTIONS:
        raise ValueError(f"unknown corruption {name!r}; choose from {sorted(CORRUPTIONS)}")
    lv = _level(level)
    key = [int(seed), lv, list(CORRUPTIONS).index(name), int(frame.index)] + [ord(c) for c in frame.sequence[-16:]]
    return CORRUPTIONS[name](frame, lv, np.random.default_rng(key), info)
