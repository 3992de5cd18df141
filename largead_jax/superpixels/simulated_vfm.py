"""A stand-in for vision foundation models on the procedural scenes.

Real SAM / SEEM cannot run here (no weights can be downloaded), so masks come from the
renderer's buffers (semantic class, instance and part of every pixel) through rules that make
them behave like the models they stand for, at their granularity and with their errors. The
rules were fixed from what the models are published to do, before any ablation was run:

SAM (class-agnostic automatic masks, "more fine-grained superpixels" than SEEM, LargeAD Sec. 5;
masks at object / part level, with holes where no mask survives its filters):
- a thing instance is one mask with probability SAM_WHOLE_OBJECT, else one mask per part
  (car body and cabin, truck cab and cargo, pedestrian body and head, bicycle and rider);
- any primitive (a part, a building block, a trunk or crown) is split into its visible faces
  with probability SAM_FACE_SPLIT (flat-shaded faces separate, as SAM's subpart masks do);
- ground is cut per class into SAM_GROUND_CELL regions (stuff becomes a few large regions);
- masks smaller than SAM_MIN_AREA of the image are dropped: their pixels are left uncovered
  with probability SAM_SMALL_HOLE, else taken by the nearest mask (the masks that overlap them);
- boundaries are displaced by a smooth random field of SAM_BOUNDARY_PX pixels (std).

SEEM (panoptic segmentation with a class per mask, "compact, semantically aligned"):
- one mask per thing instance, one per *vocabulary* class for stuff (two true classes that SEEM
  names alike become one mask: road and sidewalk both called "road", for example);
- classes come from SEEM's own vocabulary (VOCABULARY, COCO-panoptic names), never from the
  label space of the probe: CONFUSION gives, per true class, the probability of each vocabulary
  class (many-to-one: pedestrians and cyclists are both "person"; confusions: a truck is
  sometimes a bus); a class absent from SEEM's vocabulary (pole) gets a neighbour's name or is
  missed. One draw per mask and image, as SEEM runs per image;
- instances smaller than SEEM_MIN_AREA of the image, and "missed" draws, are absorbed by the
  surrounding masks (panoptic output covers the image);
- boundaries are displaced by SEEM_BOUNDARY_PX pixels (std): its masks come from a decoder at
  a quarter of the resolution.
Draws are seeded per image (`seed`), so a frame's masks are reproducible. Use the importers of
vfm_import.py / vfm_files.py for masks of the real models.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..data.frame import Camera
from ..data.synthetic import classes as C

RULES_VERSION = 2  # bump when a rule changes: prepared masks of older rules are then redone
SAM_WHOLE_OBJECT = 0.3
SAM_FACE_SPLIT = 0.3
SAM_GROUND_CELL = (24.0, 8.0)   # metres (along, across the street); the renderer's cells are 8 x 4 m
SAM_MIN_AREA = 0.0015
SAM_SMALL_HOLE = 0.5
SAM_BOUNDARY_PX = 1.0
SEEM_MIN_AREA = 0.001
SEEM_BOUNDARY_PX = 2.5

VOCABULARY = ("person", "bicycle", "car", "bus", "truck", "traffic light", "stop sign", "fence", "road",
              "pavement", "dirt", "grass", "tree", "building", "house", "wall")
_V = {n: i for i, n in enumerate(VOCABULARY)}
MISSED = -1
# true class of the embedded scenes -> ((vocabulary class or MISSED, probability), ...)
CONFUSION = {
    C.ROAD: (("road", 0.85), ("pavement", 0.10), ("dirt", 0.05)),
    C.SIDEWALK: (("pavement", 0.75), ("road", 0.20), ("dirt", 0.05)),
    C.TERRAIN: (("grass", 0.55), ("dirt", 0.35), ("pavement", 0.10)),
    C.BUILDING: (("building", 0.70), ("house", 0.20), ("wall", 0.10)),
    C.VEGETATION: (("tree", 0.85), ("grass", 0.10), ("fence", 0.05)),
    C.POLE: (("fence", 0.35), ("building", 0.15), ("traffic light", 0.10), (MISSED, 0.40)),
    C.SIGN: (("stop sign", 0.40), ("traffic light", 0.30), ("building", 0.10), (MISSED, 0.20)),
    C.CAR: (("car", 0.92), ("truck", 0.08)),
    C.TRUCK: (("truck", 0.70), ("bus", 0.20), ("car", 0.10)),
    C.PEDESTRIAN: (("person", 0.95), (MISSED, 0.05)),
    C.CYCLIST: (("person", 0.60), ("bicycle", 0.40)),
}
_OBJECT_PART = 1000          # part buffer: 1000 + primitive * 8 + face for objects
_GROUND_PART = 10_000_000    # 10_000_000 + ground cell (8 m x 4 m) for the ground


def _draw(rng, table) -> int:
    names, p = zip(*table)
    k = rng.choice(len(names), p=np.asarray(p) / np.sum(p))
    return MISSED if names[k] == MISSED else _V[names[k]]


def _renumber(key: np.ndarray):
    """(ids (H, W) int32 0..M-1, -1 where key < 0; the key of each id)."""
    valid = key >= 0
    uniq, inv = np.unique(key[valid], return_inverse=True)
    ids = np.full(key.shape, -1, np.int32)
    ids[valid] = inv
    return ids, uniq


def _absorb(ids: np.ndarray, fill: np.ndarray) -> np.ndarray:
    """Pixels in `fill` take the id of the nearest pixel that has one (and is not filled)."""
    if not fill.any():
        return ids
    src = (ids >= 0) & ~fill
    if not src.any():
        return np.where(fill, -1, ids)
    _, (r, c) = ndimage.distance_transform_edt(~src, return_indices=True)
    return np.where(fill, ids[r, c], ids)


def _small(ids: np.ndarray, min_area: float) -> np.ndarray:
    """Pixels of masks whose area is under min_area of the image."""
    counts = np.bincount(ids[ids >= 0].ravel(), minlength=int(ids.max()) + 1 if (ids >= 0).any() else 0)
    return (ids >= 0) & (counts[np.maximum(ids, 0)] < min_area * ids.size)


def _jitter(ids: np.ndarray, sigma: float, rng) -> np.ndarray:
    """Boundaries displaced by a smooth random field (std `sigma` pixels, correlated over ~8 px)."""
    h, w = ids.shape
    coarse = rng.normal(0.0, sigma, (2, h // 8 + 2, w // 8 + 2))
    dy, dx = (ndimage.zoom(f, (h / f.shape[0], w / f.shape[1]), order=1)[:h, :w] for f in coarse)
    ii, jj = np.mgrid[:h, :w]
    r = np.clip(np.rint(ii + dy), 0, h - 1).astype(np.int64)
    c = np.clip(np.rint(jj + dx), 0, w - 1).astype(np.int64)
    return ids[r, c]


def _sam(sem, inst, part, rng):
    obj = part >= _OBJECT_PART
    obj &= part < _GROUND_PART
    prim = np.where(obj, (part - _OBJECT_PART) // 8, -1)
    face = np.where(obj, (part - _OBJECT_PART) % 8, 0)
    prims = np.unique(prim[obj])
    split = dict(zip(prims.tolist(), (rng.random(len(prims)) < SAM_FACE_SPLIT).tolist()))
    things = np.unique(inst[obj & (inst > 0)])
    whole = dict(zip(things.tolist(), (rng.random(len(things)) < SAM_WHOLE_OBJECT).tolist()))
    key = np.full(sem.shape, -1, np.int64)
    # objects: whole instance, a primitive, or a face of a primitive
    is_whole = obj & (inst > 0) & np.isin(inst, [i for i, w in whole.items() if w])
    is_face = obj & ~is_whole & np.isin(prim, [p for p, f in split.items() if f])
    key = np.where(obj, (prim + 1) * 16, key)
    key = np.where(is_face, (prim + 1) * 16 + 1 + face, key)
    key = np.where(is_whole, (1 << 40) + inst, key)
    # ground: the renderer's 8 x 4 m cells grouped into SAM_GROUND_CELL regions, per class
    ground = part >= _GROUND_PART
    cell = part - _GROUND_PART
    cx, cy = cell // 64 - 10000, cell % 64 - 32
    gx, gy = (int(round(SAM_GROUND_CELL[0] / 8.0)), int(round(SAM_GROUND_CELL[1] / 4.0)))
    region = ((cx // gx + 1000) * 64 + (cy // gy + 32)) * 16 + np.maximum(sem, 0)
    key = np.where(ground, (1 << 44) + region, key)
    ids, _ = _renumber(key)
    small = _small(ids, SAM_MIN_AREA)
    hole = small & (rng.random() < SAM_SMALL_HOLE)  # one draw per image: SAM's filters act on a whole image
    ids = _absorb(np.where(hole, -1, ids), small & ~hole)
    return _renumber(_jitter(ids, SAM_BOUNDARY_PX, rng))[0], None


def _seem(sem, inst, rng):
    thing = np.isin(sem, C.THING_CLASSES) & (inst > 0)
    vocab = np.full(sem.shape, -1, np.int64)
    for s in np.unique(sem[(sem >= 0) & ~thing]):     # stuff: one name per true class and image
        vocab[(sem == s) & ~thing] = _draw(rng, CONFUSION[int(s)])
    key = np.where(vocab >= 0, vocab, -1)
    missed = (sem >= 0) & ~thing & (vocab < 0)
    for i in np.unique(inst[thing]):                   # things: one mask and one name per instance
        m = thing & (inst == i)
        v = _draw(rng, CONFUSION[int(np.bincount(sem[m]).argmax())])
        if v == MISSED or m.sum() < SEEM_MIN_AREA * sem.size:
            missed |= m
        else:
            key[m] = (1 << 20) + int(i) * 64 + v
    ids, keys = _renumber(key)
    ids = _jitter(_absorb(ids, missed), SEEM_BOUNDARY_PX, rng)
    ids, used = _renumber(ids)
    k = keys[used]
    return ids, np.where(k >= (1 << 20), k % 64, k).astype(np.int32)


def simulated_vfm(camera: Camera, mode: str, seed: int = 0):
    """(ids (H, W) int32 with -1 = no mask, class per id (M,) int32 in VOCABULARY or None)."""
    if camera.part is None or camera.semantic is None or camera.instance is None:
        raise ValueError(f"camera {camera.name}: the simulated VFM needs renderer buffers (synthetic sources only)")
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, {"sam": 1, "seem": 2}.get(mode, 0)])
    sem, inst, part = (np.asarray(a, np.int64) for a in (camera.semantic, camera.instance, camera.part))
    if mode == "sam":
        return _sam(sem, inst, part, rng)
    if mode == "seem":
        return _seem(sem, inst, rng)
    raise ValueError(f"unknown simulated VFM mode {mode!r}: 'sam' or 'seem'")
