"""The eight corruptions change what they should and nothing else; mCE / mRR against the paper."""
import numpy as np
import pytest

from largead_jax.data.sources import load_source
from largead_jax.data.synthetic.classes import VEHICLE_CLASSES
from largead_jax.downstream.corruptions import CORRUPTIONS, SourceInfo, corrupt, ring_index
from largead_jax.downstream.metrics import NUSCENES_C_MINKUNET18, mce_mrr

INFO = SourceInfo(vehicle_classes=VEHICLE_CLASSES)


@pytest.fixture(scope="module")
def frames():
    nus = load_source("synthetic:nuscenes_like", num_scenes=1, frames_per_scene=1, cameras=False, seed=4)[0]
    kit = load_source("synthetic:kitti_like", num_scenes=1, frames_per_scene=1, cameras=False, seed=4)[0]
    return {"nuscenes_like": nus, "kitti_like": kit}


def _rows(points):
    return {tuple(r) for r in np.asarray(points, np.float32)}


def _changed(clean, out):
    """Damage: points removed + points displaced (positions not in the clean scan) + the
    relative intensity lost by the points left in place (capped at 1 per point)."""
    inten = {tuple(p): i for p, i in zip(clean.points, clean.features[:, 0])}
    dimmed = sum(min(abs(i - inten[tuple(p)]) / max(abs(inten[tuple(p)]), 1e-3), 1.0)
                 for p, i in zip(out.points, out.features[:, 0]) if tuple(p) in inten)
    return len(clean.points) - len(out.points) + len(_rows(out.points) - _rows(clean.points)) + dimmed


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_deterministic_aligned_and_growing_with_severity(frames, name):
    f = frames["nuscenes_like"]
    outs = [corrupt(f, name, lv, info=INFO) for lv in range(3)]
    again = corrupt(f, name, 2, info=INFO)
    np.testing.assert_array_equal(outs[2].points, again.points)
    np.testing.assert_array_equal(outs[2].labels, again.labels)
    other = corrupt(f, name, 2, seed=7, info=INFO)
    if name != "cross_sensor":  # the one corruption without randomness
        assert not (len(other.points) == len(again.points) and np.array_equal(other.points, again.points))
    for o in outs:
        assert len(o.labels) == len(o.points) == len(o.features)
        # every point either is a clean point with its clean label, or carries the ignore label
        lut = {tuple(p): lab for p, lab in zip(f.points, f.labels)}
        same = np.array([tuple(p) in lut for p in o.points])
        if name != "motion_blur":  # motion blur moves every point and keeps its label
            assert all(lut[tuple(p)] == lab for p, lab in zip(o.points[same], o.labels[same]))
            assert (o.labels[~same] == 0).all()
    if name == "motion_blur":  # every point moves: severity is the size of the move
        changed = [float(np.linalg.norm(o.points - f.points, axis=1).mean()) for o in outs]
    else:
        changed = [_changed(f, o) for o in outs]
    assert changed[0] < changed[1] < changed[2], changed
    assert changed[0] > 0


def test_beam_missing_removes_whole_rings_only(frames):
    for prof, beams in (("nuscenes_like", 32), ("kitti_like", 64)):
        f = frames[prof]
        ring = ring_index(f)
        assert ring.max() + 1 == beams   # kitti_like has no ring feature: derived from elevation
        for lv, dropped in enumerate((8, 16, 24)):
            o = corrupt(f, "beam_missing", lv, info=INFO)
            kept = np.unique(ring_index(o)) if prof == "nuscenes_like" else None
            removed = ~np.isin(np.arange(len(f.points)), _index_of(f, o))
            gone = np.unique(ring[removed])
            assert len(gone) == dropped * beams // 32
            assert not np.isin(ring[~removed], gone).any()    # a dropped ring loses every point
            if kept is not None:
                assert len(kept) == beams - len(gone)


def _index_of(clean, out):
    pos = {tuple(p): i for i, p in enumerate(clean.points)}
    return np.array([pos[tuple(p)] for p in out.points])


def test_incomplete_echo_touches_only_vehicles(frames):
    f = frames["nuscenes_like"]
    veh = np.isin(f.labels, VEHICLE_CLASSES)
    for lv, frac in enumerate((0.75, 0.85, 0.95)):
        o = corrupt(f, "incomplete_echo", lv, info=INFO)
        idx = _index_of(f, o)
        kept = np.zeros(len(f.points), bool)
        kept[idx] = True
        assert kept[~veh].all()
        assert abs((~kept[veh]).mean() - frac) < 0.05
    with pytest.raises(ValueError, match="vehicle"):
        corrupt(f, "incomplete_echo", 0)


def test_cross_sensor_halves_the_points_and_drops_beams(frames):
    f = frames["nuscenes_like"]
    for lv in range(3):
        o = corrupt(f, "cross_sensor", lv, info=INFO)
        assert len(o.points) <= len(f.points) // 2 + 1
    light = corrupt(f, "cross_sensor", 0, info=INFO)
    assert set(np.unique(ring_index(light))).isdisjoint(range(1, 32, 4))


def test_crosstalk_displaces_the_stated_fraction(frames):
    f = frames["nuscenes_like"]
    for lv, frac in enumerate((0.006, 0.008, 0.01)):
        o = corrupt(f, "crosstalk", lv, info=INFO)
        assert len(o.points) == len(f.points)
        moved = np.linalg.norm(o.points - f.points, axis=1) > 0
        assert moved.sum() == round(frac * len(f.points))
        assert (o.labels[moved] == 0).all() and (o.labels[~moved] == f.labels[~moved]).all()


def test_motion_blur_moves_points_by_sigma(frames):
    f = frames["kitti_like"]
    for lv, s in enumerate((0.04, 0.08, 0.10)):
        o = corrupt(f, "motion_blur", lv, info=INFO)
        d = o.points - f.points
        jitter = d - d.mean(0)
        assert abs(jitter.std() - s) < 0.1 * s
        np.testing.assert_array_equal(o.labels, f.labels)


def test_wet_ground_only_touches_ground(frames):
    f = frames["nuscenes_like"]
    o = corrupt(f, "wet_ground", 2, info=INFO)
    idx = _index_of(f, o)
    lost = np.setdiff1d(np.arange(len(f.points)), idx)
    z0 = np.median(f.points[f.labels == 1, 2])      # road height
    near_ground = np.abs(f.points[:, 2] - z0) < 0.3  # the RANSAC band (0.25 m) and its tilt
    assert len(lost) > 0 and near_ground[lost].all()
    changed = o.features[:, 0] != f.features[idx, 0]
    assert changed.any() and near_ground[idx][changed].all()


def test_fog_and_snow_scatter_near_the_sensor(frames):
    f = frames["nuscenes_like"]
    r0 = np.linalg.norm(f.points, axis=1)
    for name in ("fog", "snow"):
        o = corrupt(f, name, 2, info=INFO)
        made = o.labels == 0  # the clean scan's unlabelled points sit at the far range
        assert made.any()
        r = np.linalg.norm(o.points[made], axis=1)
        assert np.median(r) < np.median(r0)     # scattered returns come from closer than the targets


def test_bad_names_and_levels():
    f = load_source("synthetic:kitti_like", num_scenes=1, frames_per_scene=1, cameras=False)[0]
    with pytest.raises(ValueError, match="unknown corruption"):
        corrupt(f, "hail", 0)
    with pytest.raises(ValueError, match="severity"):
        corrupt(f, "fog", 3)


def test_mce_mrr_reproduce_the_paper():
    base = {k: v for k, v in NUSCENES_C_MINKUNET18.items() if k != "clean"}
    names = list(base)
    random = dict(zip(names, [62.96, 70.65, 55.48, 51.71, 62.01, 31.56, 59.64, 39.41]))
    s = mce_mrr(random, 74.66, base)
    assert round(s["mCE"], 2) == 112.20 and round(s["mRR"], 2) == 72.57
    seal = dict(zip(names, [72.66, 74.31, 66.22, 66.14, 65.96, 57.44, 59.87, 39.85]))
    s = mce_mrr(seal, 75.60, base)   # Seal's clean mIoU: its 100% fine-tuning row
    assert round(s["mCE"], 2) == 92.63 and round(s["mRR"], 2) == 83.08


def test_mce_mrr_per_level_by_hand():
    s = mce_mrr({"fog": [0.5, 0.4, 0.3]}, 0.6, {"fog": [0.6, 0.5, 0.4]}, scale=1.0)
    assert s["CE"]["fog"] == pytest.approx(100 * 1.8 / 1.5)
    assert s["RR"]["fog"] == pytest.approx(100 * 0.4 / 0.6)
    with pytest.raises(ValueError, match="baseline"):
        mce_mrr({"snow": 1.0}, 1.0, {"fog": 1.0})
