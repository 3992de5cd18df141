"""Temporal segments: RANSAC ground, HDBSCAN over aggregated frames, the index map, the cache."""
import json

import numpy as np
import pytest

from largead_jax.prepared import cache
from largead_jax.data.frame import Frame
from largead_jax.prepared.prepare import is_prepared
from largead_jax.prepared.temporal import prepare_temporal, temporal_groups
from largead_jax.data.sources import load_source
from largead_jax.data.synthetic.classes import VEHICLE_CLASSES
from largead_jax.prepared.temporal_segments import SegmentParams, purity_coverage, ransac_ground, temporal_segments

GROUND = (1, 2, 3)  # road, sidewalk, terrain


def _pose(yaw, t):
    c, s = np.cos(yaw), np.sin(yaw)
    P = np.eye(4)
    P[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    P[:3, 3] = t
    return P


def _box(rng, centre, half, n):
    return centre + rng.uniform(-1, 1, (n, 3)) * half


def test_ransac_finds_a_tilted_plane_exactly():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-20, 20, (4000, 2))
    z = 0.03 * xy[:, 0] - 0.02 * xy[:, 1] - 1.8 + rng.normal(0, 0.02, 4000)   # a gentle slope
    objects = _box(rng, np.array([5.0, 3.0, 0.0]), np.array([2.0, 1.0, 0.7]), 1500)
    pts = np.concatenate([np.c_[xy, z], objects])
    g = ransac_ground(pts, distance=0.25, iterations=200, seed=1)
    assert g[:4000].all()
    # box points are above the plane by more than the threshold except its lowest slice
    height = objects[:, 2] - (0.03 * objects[:, 0] - 0.02 * objects[:, 1] - 1.8)
    np.testing.assert_array_equal(g[4000:], np.abs(height) < 0.25)


def test_ransac_ignores_walls():
    rng = np.random.default_rng(1)
    wall = np.c_[rng.uniform(-20, 20, 6000), np.full(6000, 8.0), rng.uniform(-1.8, 10, 6000)]  # more points
    floor = np.c_[rng.uniform(-20, 20, (3000, 2)), np.full(3000, -1.8)]
    g = ransac_ground(np.concatenate([wall, floor]))
    assert g[6000:].all() and g[:6000].mean() < 0.05


def test_index_map_and_poses_on_a_hand_made_pair():
    """Two boxes fixed in the world seen from two ego poses: each box has one id in both frames,
    ground points are -1, and every point's id is that of its own box."""
    rng = np.random.default_rng(2)
    world = [np.array([10.0, 4.0, 0.0]), np.array([14.0, -5.0, 0.5])]  # clear of the ground band
    frames, owners = [], []
    for k, pose in enumerate([_pose(0.0, [0, 0, 0]), _pose(0.3, [2.0, 0.5, 0.0])]):
        inv = np.linalg.inv(pose)
        parts, own = [], []
        floor = np.c_[rng.uniform(-25, 25, (5000, 2)), np.full(5000, -1.8)]
        parts.append(floor)
        own.append(np.full(5000, -1))
        for b, c in enumerate(world):
            p = _box(rng, c, np.array([1.0, 1.0, 0.5]), 3000)
            parts.append(p @ inv[:3, :3].T + inv[:3, 3])
            own.append(np.full(3000, b))
        order = rng.permutation(sum(len(p) for p in parts))  # arbitrary point order
        pts = np.concatenate(parts)[order]
        frames.append(Frame(points=pts.astype(np.float32), features=np.zeros((len(pts), 1), np.float32), cameras=[],
                            pose=pose, timestamp=k * 0.1, source="test", sequence="s", index=k))
        owners.append(np.concatenate(own)[order])
    ids = temporal_segments(frames, SegmentParams(voxel=0.15, min_cluster_size=20))
    for f, i, o in zip(frames, ids, owners):
        assert i.shape == (f.num_points,) and i.dtype == np.int32
        assert (i[o == -1] == -1).all()
        for b in range(2):
            seg = np.unique(i[o == b])
            assert len(seg) == 1 and seg[0] >= 0, seg
    assert {int(np.unique(ids[0][owners[0] == b][ids[0][owners[0] == b] >= 0])[0]) for b in range(2)} == {0, 1}
    for b in range(2):  # same id across the frames
        assert set(ids[0][owners[0] == b]) - {-1} == set(ids[1][owners[1] == b]) - {-1}


def _consistency(ids0, inst0, ids1, inst1, min_points=30):
    agree = total = 0
    for i in np.unique(inst0[inst0 > 0]):
        a, b = ids0[inst0 == i], ids1[inst1 == i]
        if (a >= 0).sum() < min_points or (b >= 0).sum() < min_points:
            continue
        total += 1
        agree += np.bincount(a[a >= 0]).argmax() == np.bincount(b[b >= 0]).argmax()
    return agree / max(total, 1), total


@pytest.mark.parametrize("profile", ["kitti_like", "nuscenes_like"])
def test_synthetic_pair_objects_keep_one_segment(profile):
    """Against the generator's instance labels: pure segments, most objects in one segment, and
    the same segment in both frames of the pair (measured: purity 0.99, coverage 0.75-0.85,
    77-80% of objects keep their segment; bounds leave room for other seeds)."""
    src = load_source(f"synthetic:{profile}", num_scenes=1, frames_per_scene=2, cameras=False)
    f0, f1 = src[0], src[1]
    ids = temporal_segments([f0, f1])
    for f, i in zip((f0, f1), ids):
        ground = np.isin(f.labels, GROUND)
        assert (i[ground] == -1).mean() > 0.99          # ground removed
    pur, cov = purity_coverage(np.concatenate(ids), np.concatenate([f0.instances, f1.instances]))
    assert pur > 0.95 and cov > 0.65, (pur, cov)
    same, n = _consistency(ids[0], f0.instances, ids[1], f1.instances)
    assert n >= 5 and same >= 0.6, (same, n)
    veh = np.isin(f0.labels, list(VEHICLE_CLASSES))
    assert (ids[0][veh] >= 0).mean() > 0.8             # vehicles are segmented, not noise


def test_purity_coverage_by_hand():
    ids = np.array([0, 0, 0, 1, 1, -1, 2])
    inst = np.array([1, 1, 2, 2, 2, 2, 0])
    # segment 0: majority inst 1 (2 of 3); segment 1: inst 2 (2 of 2) -> purity 4/5
    # inst 1: best segment holds 2 of 2; inst 2: best holds 2 of 4 -> coverage 0.75
    assert purity_coverage(ids, inst, min_points=1) == pytest.approx((0.8, 0.75))


def test_groups_from_item_names():
    items = ["a_000000", "a_000001", "a_000002", "b_000000", "b_000002", "b_000003"]
    assert temporal_groups(items, 2) == [("a_000000", ["a_000000", "a_000001"]),
                                         ("a_000001", ["a_000001", "a_000002"]),
                                         ("b_000002", ["b_000002", "b_000003"])]
    assert [a for a, _ in temporal_groups(items, 3)] == ["a_000000"]


def test_prepare_caches_temporal_pairs_and_redoes_them_on_new_params(tiny_prepared):
    c, root = tiny_prepared
    src = cache.PreparedSource(root, "train", c.data.sources.nusc.name)
    anchors = src.temporal_anchors()
    assert anchors == list(range(len(src) - 1))         # every frame but the last has a partner
    ids, j, pids = src.temporal(anchors[0])
    assert j == anchors[0] + 1
    assert len(ids) == src[anchors[0]].num_points and len(pids) == src[j].num_points
    assert set(np.unique(ids)) & set(np.unique(pids)) - {-1}   # shared segments across the pair
    assert src.temporal(len(src) - 1) is None
    assert is_prepared(c, root)
    c2 = c.copy_and_resolve_references()
    c2.data.temporal.min_cluster_size = 25
    assert not is_prepared(c2, root)                       # a parameter change invalidates the cache
    params = SegmentParams(min_cluster_size=25)
    out = cache.source_dir(root, c.data.sources.nusc.name, "train")
    rec_path = cache.temporal_paths(out, src.items[0])[1]
    before = rec_path.stat().st_mtime_ns
    assert prepare_temporal(out, params, progress=False) == len(anchors)
    assert json.loads(rec_path.read_text())["params"]["min_cluster_size"] == 25 and rec_path.stat().st_mtime_ns > before
    assert prepare_temporal(out, params, progress=False) == 0   # resumable: nothing left
    prepare_temporal(out, SegmentParams(), progress=False)      # restore the fixture's parameters
    npz = cache.temporal_paths(out, src.items[0])[0]
    data = npz.read_bytes()
    npz.write_bytes(data[: len(data) // 2])
    with pytest.raises(cache.CacheError, match="checksum"):
        src.temporal(0)
    npz.write_bytes(data)


def test_bev_draws_the_sensor_box_where_its_pose_puts_it():
    from largead_jax.viz.draw import bev

    none = np.zeros((0, 3))
    for ego, rows, cols in [((10.0, 5.0, 0.0), (284, 316), (342, 358)),      # 3.2 m along x, 1.6 m along y
                            ((0.0, 0.0, np.pi / 2), (392, 408), (384, 416))]:  # turned left: long side along y
        img = bev(none, none, extent=40.0, size=800, ego=ego)  # 10 px per metre, origin at (400, 400)
        r, c = np.nonzero((img == 255).all(-1))
        assert (r.min(), r.max()) == rows and (c.min(), c.max()) == cols


def test_hdbscan_labels_are_sklearns_where_no_distances_tie():
    """min_samples=1 makes the mutual reachability the plain distance, which never ties on random
    points: then the tie order cannot matter and sklearn's HDBSCAN must agree exactly. With
    min_samples=5, edges that take one point's core distance tie, and only such points may differ."""
    from sklearn.cluster import HDBSCAN

    from largead_jax.prepared.temporal_segments import hdbscan_labels

    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(c, 0.3, (150, 3)) for c in ([0, 0, 0], [3, 0, 0], [0, 4, 1])]
                       + [rng.uniform(-4, 8, (60, 3))])
    want = HDBSCAN(min_cluster_size=20, min_samples=1, copy=True).fit_predict(x)
    assert want.max() == 2
    np.testing.assert_array_equal(hdbscan_labels(x, 20, 1), want)
    want5 = HDBSCAN(min_cluster_size=20, min_samples=5, copy=True).fit_predict(x)
    assert (hdbscan_labels(x, 20, 5) != want5).sum() <= 2


_GRID_CLUSTER = """
import hashlib, sys
import numpy as np
from largead_jax.prepared.temporal_segments import hdbscan_labels
rng = np.random.default_rng(1)
# voxel centres: a grid, so most mutual-reachability distances tie
cells = np.unique(np.floor(np.concatenate([rng.normal(c, 0.6, (900, 3)) for c in ([0, 0, 0], [2.5, 0, 0], [0, 3, 0])])
                           / 0.15), axis=0)
lab = hdbscan_labels((cells + 0.5) * 0.15, 20, 5)
print(lab.max(), hashlib.sha1(lab.astype(np.int64).tobytes()).hexdigest())
"""


def test_temporal_clusters_do_not_depend_on_the_cpus_simd_extensions():
    """numpy's default sort orders ties by the CPU's SIMD dispatch: with it turned off (as on a
    CPU without AVX2) the clusters of grid-tied voxel centres must not change."""
    import os
    import subprocess
    import sys

    def run(**env):
        out = subprocess.run([sys.executable, "-c", _GRID_CLUSTER], env={**os.environ, **env}, capture_output=True,
                             text=True, check=True)
        return out.stdout.split()

    here, scalar = run(), run(NPY_DISABLE_CPU_FEATURES="X86_V3 X86_V4 AVX512_ICL AVX512_SPR")
    assert int(here[0]) >= 1  # several clusters: the comparison means something
    assert here == scalar
