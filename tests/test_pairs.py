"""Temporal pairs in the pretraining loader: both frames of a pair see one place, and rows of a
table see the same scans, cameras, crops and augmentation (their random streams are keyed by
seed, step and source, not by what the row changes)."""
import ml_collections as mlc
import numpy as np
import pytest

from largead_jax.defaults import synthetic_source
from largead_jax.train.loader import PretrainLoader


@pytest.fixture(scope="module")
def two_sources(tmp_path_factory):
    from conftest import tiny_config
    from largead_jax.prepared.prepare import prepare

    c = tiny_config()
    c.data.sources = mlc.ConfigDict(dict(N=synthetic_source("nuscenes_like", 1, 1, 3),
                                         K=synthetic_source("kitti_like", 1, 1, 2)))
    root = tmp_path_factory.mktemp("pairs_data")
    c.data.dataset_dir = str(root)
    prepare(c, root, progress=False)
    return c, root


def _ablation_like(two_sources, sources="N", kind="sam", stc=True, p2s=True, points=12000, crop="spatial"):
    """The embedded ablation's per-scan settings (configs/ablation.py, full setting)."""
    c, _ = two_sources
    c = c.copy_and_resolve_references()
    for k in ("N", "K"):
        c.data.sources[k].share = float(k in sources)
    c.model.buckets = (16384, 32768, 65536)
    c.pretrain.update(batch_size=2 * len(sources), cameras_per_scan=1, image_hw=(192, 320), superpixel_kind=kind,
                      max_points_per_scan=points, crop=crop, temporal_pairs=True, mixing="fixed")
    c.loss.vfm.enabled = True
    c.loss.tmp.enabled, c.loss.p2s.enabled = stc, p2s
    return c


def _scans(loader, steps):
    """(source key, item, points) of every scan the loader builds in `steps`, in order."""
    got, scan = [], loader._scan

    def spy(entry, index, *a, **k):
        out = scan(entry, index, *a, **k)
        got.append((entry.key, index, out["points"]))
        return out

    loader._scan = spy
    for s in steps:
        loader.batch(s)
    return got


def test_the_frames_of_a_pair_see_one_place(two_sources):
    c = _ablation_like(two_sources)
    ld = PretrainLoader(c, c.data.dataset_dir)
    aligned, stats = [], []
    for (_, _, p0), (_, _, p1) in zip(*[iter(_scans(ld, range(16)))] * 2):
        assert len(p0) == len(p1) == 12000  # cropped (nuScenes-like frames have ~30k points)
    for s in range(16):
        _, st = ld.batch(s)
        stats.append(st)
    for st in stats:
        assert 0 < st["pairs/shared_fraction"] <= st["pairs/aligned_fraction"] <= 1
        aligned.append(st["pairs/aligned_fraction"])
    # the segments of frame t's crop are found in frame t+n's crop (independent crops and
    # cameras kept about half of them on these data)
    assert np.mean(aligned) >= 0.7
    full = PretrainLoader(_ablation_like(two_sources, points=0), c.data.dataset_dir)
    st = [full.batch(s)[1] for s in range(4)]
    assert all(x["pairs/shared_fraction"] == 1.0 for x in st)  # uncropped: every shared segment is kept
    # the loader's other crop, each frame thinned at random to the same 12,000 points: the issue's
    # mean shared fraction >= 0.7, which no 12,000-point region reaches (docs/results/ablation.md)
    thin = PretrainLoader(_ablation_like(two_sources, crop="random"), c.data.dataset_dir)
    st = [thin.batch(s)[1] for s in range(16)]
    assert np.mean([x["pairs/shared_fraction"] for x in st]) >= 0.7
    assert np.mean([x["pairs/shared_fraction"] for x in stats]) < 0.7  # the spatial crop's, for contrast
    # a region that does reach it: the 12,000 points outside a disk at frame t's sensor (both frames)
    outer = PretrainLoader(_ablation_like(two_sources, crop="outer"), c.data.dataset_dir)
    for (_, _, p0), (_, _, p1) in zip(*[iter(_scans(outer, range(4)))] * 2):
        assert len(p0) == len(p1) == 12000
    st = [outer.batch(s)[1] for s in range(16)]
    assert np.mean([x["pairs/shared_fraction"] for x in st]) >= 0.7


def test_rows_of_a_table_see_the_same_points(two_sources):
    root = two_sources[0].data.dataset_dir
    steps = range(4)
    a = _scans(PretrainLoader(_ablation_like(two_sources, kind="slic", stc=False, p2s=False), root), steps)
    c_sam = _scans(PretrainLoader(_ablation_like(two_sources, kind="sam", stc=False, p2s=False), root), steps)
    f = _scans(PretrainLoader(_ablation_like(two_sources), root), steps)
    g = _scans(PretrainLoader(_ablation_like(two_sources, sources="NK"), root), steps)
    assert len(a) == len(c_sam) == len(f) == 8 and len(g) == 16
    for x, y in zip(a, c_sam):  # (a) SLIC and (c) SAM: the same scans, crops and augmentation
        assert x[:2] == y[:2]
        np.testing.assert_array_equal(x[2], y[2])
    for x, y in zip(a, f):      # and (f), whose losses differ
        np.testing.assert_array_equal(x[2], y[2])
    g_n = [x for x in g if x[0] == "N"]
    assert len(g_n) == 8 and {x[0] for x in g} == {"N", "K"}
    for x, y in zip(f, g_n):    # (g) adds K's pair: its N pairs are (f)'s
        assert x[:2] == y[:2]
        np.testing.assert_array_equal(x[2], y[2])
    assert any(not np.array_equal(x[2], y[2]) for x, y in zip(f[::2], f[1::2]))  # the frames differ


def _measure_module():
    from pathlib import Path

    from largead_jax.common.cli import load_module

    return load_module(Path(__file__).parents[1] / "experiments" / "measure_pair_crops.py")


def test_kept_fraction_of_a_planted_pair_by_hand():
    """Points at x = 0..99 on a line, segment = x // 10 (world); frame t+n's LiDAR sits 5 m
    further along x. A 30-point crop around the world origin keeps world x 0..29 of frame t
    (segments 0-2) and world x 5..34 of frame t+n (segments 0-3): 3 of the 10 shared segments."""
    from types import SimpleNamespace

    m = _measure_module()
    x = np.arange(100, dtype=np.float32)
    pts = np.stack([x, np.zeros(100), np.zeros(100)], 1).astype(np.float32)
    pose1 = np.eye(4)
    pose1[0, 3] = 5.0
    frames = [SimpleNamespace(points=pts, pose=np.eye(4)), SimpleNamespace(points=pts, pose=pose1)]
    ids = [(x // 10).astype(np.int32), ((x + 5) // 10).astype(np.int32)]  # frame t+n: world x = x + 5
    ids[1][ids[1] >= 10] = -1  # world x >= 100 is beyond frame t's last segment
    assert m.kept_fraction(frames, ids, np.zeros(3), 30) == 0.3
    # outside a disk at the world origin: world x 70..99 of frame t (segments 7-9), world x 75..104 of
    # frame t+n (segments 7-9, and points beyond frame t's last segment): 3 of 10 again; at 85 points
    # frame t keeps x 15..99 (segments 1-9), frame t+n world x 20..104 (segments 2-9): 8 of 10
    assert m.kept_fraction(frames, ids, np.zeros(3), 30, mode="outer") == 0.3
    assert m.kept_fraction(frames, ids, np.zeros(3), 85, mode="outer") == 0.8
    assert m.kept_fraction(frames, ids, np.zeros(3), 85) == 0.9  # the disk: x 0..84 and world 5..89 (0-8)
    # camera-visible points x 0..49 (both frames): the disk keeps 30 of them in each, the outer crop none
    seen = [np.arange(50)] * 2
    assert m.visible_kept(frames, seen, np.zeros(3), 30) == 0.6
    assert m.visible_kept(frames, seen, np.zeros(3), 30, mode="outer") == 0.0
    assert m.kept_fraction(frames, ids, np.zeros(3), 0) == 1.0  # no cap: nothing cropped
    # thinned at random (centre None): 4 of 100 points dropped per frame cannot empty a segment
    # (the smallest, frame t+n's segment 0, has 5 points), so every shared segment stays
    assert all(m.kept_fraction(frames, ids, None, 96, np.random.default_rng(s)) == 1.0 for s in range(5))
    # one-point segments, both frames at one pose: each frame keeps 50 at random on its own, so a
    # segment stays in both with probability 1/4 (a shared selection or a region would keep 1/2)
    same = [SimpleNamespace(points=pts, pose=np.eye(4))] * 2
    one = [np.arange(100, dtype=np.int32)] * 2
    got = [m.kept_fraction(same, one, None, 50, np.random.default_rng(s)) for s in range(20)]
    assert abs(np.mean(got) - 0.25) < 0.03 and m.kept_fraction(same, one, np.zeros(3), 50) == 0.5


def test_the_crop_measure_reproduces_the_loaders_shared_fraction(two_sources):
    """With one pair per step, the measure's 'loader' column is the fraction the loader logs."""
    m = _measure_module()
    c = _ablation_like(two_sources)
    ld = PretrainLoader(c, c.data.dataset_dir)
    rows = m.measure(ld, 4, [12000], 4, 0)
    assert all(r["prepared_shared"] > 0 for r in rows)
    for r in rows:
        assert r["loader_12000"] == ld.batch(r["step"])[1]["pairs/shared_fraction"]
        assert r["loader_12000"] <= r["best_12000"] <= 1
