"""Panoptic segmentation: the grouping of shifted thing points, the centre offsets, the job end
to end, and the panoptic labels of the readers."""
import json

import numpy as np
import pytest

from largead_jax.downstream.finetune import centre_offsets
from largead_jax.downstream.panoptic import cluster_instances, min_points_rule


def test_cluster_instances_by_hand():
    rng = np.random.default_rng(0)
    a = rng.normal([0, 0], 0.3, (50, 2))
    b = rng.normal([10, 0], 0.3, (40, 2))
    road = rng.uniform(-5, 5, (30, 2))
    pts = np.concatenate([np.c_[a, np.zeros(50)], np.c_[b, np.zeros(40)], np.c_[road, np.zeros(30)]])
    sem = np.array([8] * 90 + [1] * 30)
    zero = np.zeros((120, 2))
    inst = cluster_instances(pts, sem, zero, (8,), 0.5)
    assert (inst[90:] == 0).all() and len(set(inst[:50])) == 1 and len(set(inst[50:90])) == 1
    assert inst[0] != inst[50] and inst[0] > 0
    # offsets that pull both groups onto one centre make them one instance
    pull = np.zeros((120, 2))
    pull[:90] = np.array([5.0, 0.0]) - pts[:90, :2]
    merged = cluster_instances(pts, sem, pull, (8,), 0.5)
    assert len(set(merged[:90])) == 1
    # two classes never share an instance, even where they overlap
    sem2 = sem.copy()
    sem2[50:90] = 10
    both = cluster_instances(pts, sem2, pull, (8, 10), 0.5)
    assert set(both[:50]).isdisjoint(set(both[50:90]))


def test_centre_offsets_by_hand():
    pts = np.array([[0.0, 0, 0], [2, 0, 0], [5, 5, 0], [9, 9, 0]])
    off = centre_offsets(pts, np.array([3, 3, 7, 0]))
    np.testing.assert_allclose(off, [[1, 0], [-1, 0], [0, 0], [0, 0]])


def test_the_minimum_segment_size_follows_each_datasets_evaluator():
    # Panoptic-nuScenes' evaluate.py counts unmatched segments from 15 points, semantic-kitti-api's
    # evaluate_panoptic.py from 50; a configured value wins; the embedded scenes take 30
    assert min_points_rule("nuscenes", 0)[0] == 15
    assert min_points_rule("semantickitti", 0)[0] == 50 and min_points_rule("waymo", 0)[0] == 50
    assert min_points_rule("synthetic:nuscenes_like", 0)[0] == 30
    assert min_points_rule("nuscenes", 7) == (7, "panoptic.min_points")


def test_panoptic_job_end_to_end(tiny_prepared, tmp_path):
    import cv2

    from largead_jax.main import run

    c, _ = tiny_prepared
    c = c.copy_and_resolve_references()
    c.job = "panoptic"
    c.downstream.update(checkpoint="random", fraction_mode="scans")
    c.probe.source = "nusc"
    c.panoptic.update(fractions=(50.0,), min_points=5)
    c.finetune.update(steps=3, max_points_per_scan=3000, log_every=1, checkpoint_every=3)
    run(c, tmp_path)
    ev = json.loads((tmp_path / "eval.json").read_text())
    m = ev["models"]["random_init@50%"]
    for k in ("PQ", "PQ_dagger", "SQ", "RQ", "mIoU"):
        assert 0.0 <= m[k] <= 1.0
    assert set(m["per_class"]) == {"road", "sidewalk", "terrain", "building", "vegetation", "pole", "traffic_sign", "car",
                                   "truck", "pedestrian", "cyclist"}
    assert ev["things"] == [8, 9, 10, 11] and m["label_fraction"]["frames"] == 2
    assert (ev["min_points"], ev["min_points_from"]) == (5, "panoptic.min_points")
    pic = cv2.imread(str(tmp_path / "pictures" / "panoptic_random_init.png"))
    assert pic is not None and pic.std() > 5


def test_nuscenes_panoptic_labels(tmp_path):
    from formats import write_nuscenes
    from largead_jax.data.readers.common import ReaderError
    from largead_jax.data.sources import load_source

    src = load_source("synthetic:nuscenes_like", num_scenes=1, frames_per_scene=1, seed=5)
    f = src[0]
    write_nuscenes(tmp_path, {"scene-0001": [f]})
    (tmp_path / "splits.json").write_text(json.dumps({"train": ["scene-0001"], "val": []}))
    kw = dict(split_file=str(tmp_path / "splits.json"))
    pan = load_source("nuscenes", tmp_path, "train", panoptic=True, **kw)[0]
    seg = load_source("nuscenes", tmp_path, "train", **kw)[0]
    np.testing.assert_array_equal(pan.labels, seg.labels)  # the semantic part, as lidarseg gives it
    things = np.isin(f.labels, (8, 9, 10, 11))
    np.testing.assert_array_equal(pan.instances, np.where(things, f.instances % 1000, 0))
    assert (pan.instances[~np.isin(pan.labels, tuple(range(1, 11)))] == 0).all()
    npz = next((tmp_path / "panoptic" / "v1.0-mini").glob("*.npz"))
    data = np.load(npz)["data"]
    np.savez_compressed(npz, data=data[:-5])
    with pytest.raises(ReaderError, match=rf"{npz.name}: {len(data) - 5} panoptic labels for a scan of {len(data)}"):
        load_source("nuscenes", tmp_path, "train", panoptic=True, **kw)[0]
    stuff = data.copy()
    stuff[np.flatnonzero(data // 1000 == 24)[0]] += 3  # an instance id on driveable_surface
    np.savez_compressed(npz, data=stuff)
    with pytest.raises(ReaderError, match="stuff classes carry instance ids"):
        load_source("nuscenes", tmp_path, "train", panoptic=True, **kw)[0]
    np.savez_compressed(npz, data=np.zeros(1 << 24, np.uint16))  # a deflated bomb: sized before it is inflated
    with pytest.raises(ReaderError, match=rf"{npz.name}: entry data.npy inflates to \d+ bytes, more than the labels"):
        load_source("nuscenes", tmp_path, "train", panoptic=True, **kw)[0]


def test_semantickitti_instances_only_on_things(tmp_path):
    from formats import write_kitti
    from largead_jax.data.sources import load_source

    f = load_source("synthetic:kitti_like", num_scenes=1, frames_per_scene=1, seed=5)[0]
    write_kitti(tmp_path, "00", [f])
    lab_file = tmp_path / "sequences" / "00" / "labels" / "000000.label"
    lab = np.fromfile(lab_file, "<u4")
    road = np.flatnonzero((lab & 0xFFFF) == 40)[:5]
    lab[road] |= np.uint32(77 << 16)  # instance bits on road points (stuff)
    lab.tofile(lab_file)
    got = load_source("semantickitti", tmp_path, "train", sequences=[0])[0]
    assert (got.instances[road] == 0).all()
    car = f.labels == 8
    np.testing.assert_array_equal(got.instances[car], f.instances[car])
