"""CenterPoint: target radius and assignment by hand, targets -> decoding round trip, scene
augmentation keeping points in their boxes, and the detection job's training and prediction."""
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from largead_jax.data.frame import Boxes
from largead_jax.downstream import detection as D
from largead_jax.downstream.detection_targets import BevGrid, assign_targets, decode, draw_gaussian, gaussian_radius
from largead_jax.models.centerpoint import REG_DIMS, focal_loss, reg_loss

GRID = BevGrid(depth=2, ny=16, nx=20, x0=-8.0, y0=-6.4, cell_x=0.8, cell_y=0.8)


def _boxes(rows):
    """rows of (x, y, z, w, l, h, yaw, vx, vy, cls)."""
    r = np.array(rows, np.float64).reshape(-1, 10)
    return Boxes(r[:, :3], r[:, 3:6], r[:, 6], r[:, 7:9], r[:, 9], np.arange(1, len(r) + 1))


def test_gaussian_radius_by_hand():
    # 10 x 10 cells at overlap 0.1, CornerNet's three cases as CenterPoint / OpenPCDet write them:
    # (20 + sqrt(400 - 4 * 81.82)) / 2 = 14.26, (40 + sqrt(1600 - 16 * 90)) / 2 = 26.32,
    # (-4 + sqrt(16 + 4 * 0.4 * 90)) / 2 = 4.3246
    assert gaussian_radius(10, 10, 0.1) == pytest.approx(4.3246, abs=1e-4)
    hm = np.zeros((9, 9))
    draw_gaussian(hm, 4, 4, 2)
    assert hm[4, 4] == 1.0 and hm[4, 6] == pytest.approx(np.exp(-4 / (2 * (5 / 6) ** 2)))
    assert hm[4, 7] == 0.0 and hm[1, 4] == 0.0


def test_targets_by_hand():
    b = _boxes([[0.5, -0.3, -1.0, 2.0, 4.0, 1.5, 0.3, 1.0, -2.0, 8],      # car -> channel 0
                [30.0, 0.0, 0.0, 2.0, 4.0, 1.5, 0.0, 0.0, 0.0, 8],        # outside the grid: left out
                [1.0, 1.0, 0.0, 0.6, 0.8, 1.7, 0.0, 0.0, 0.0, 5]])        # not a detected class
    t, dropped = assign_targets([b], [np.array([0, 0, -1])], GRID, 2, np.array([0, 1]), 4)
    assert dropped == 0
    fx, fy = (0.5 + 8.0) / 0.8, (-0.3 + 6.4) / 0.8                        # 10.625, 7.625
    assert t["det_mask"][0].tolist() == [1, 0, 0, 0]
    assert t["det_index"][0, 0] == 7 * 20 + 10 and t["det_group"][0, 0] == 0
    np.testing.assert_allclose(t["det_target"][0, 0], [fx - 10, fy - 7, -1.0, np.log(4), np.log(2), np.log(1.5),
                                                       np.cos(0.3), np.sin(0.3), 1.0, -2.0], rtol=1e-6)
    hm = t["det_heatmap"][0]
    assert hm[7, 10, 0] == 1.0 and hm[..., 1].max() == 0 and (hm[..., 0] == 1.0).sum() == 1
    # over the cap (OpenPCDet's NUM_MAX_OBJS): the first box kept, the in-grid one after it counted
    b2 = _boxes([[0.5, -0.3, -1.0, 2.0, 4.0, 1.5, 0.3, 1.0, -2.0, 8], [-4.0, 2.0, 0.0, 2.0, 4.0, 1.5, 0.0, 0.0, 0.0, 8],
                 [30.0, 0.0, 0.0, 2.0, 4.0, 1.5, 0.0, 0.0, 0.0, 8]])
    t1, dropped = assign_targets([b2], [np.array([0, 0, 0])], GRID, 2, np.array([0, 1]), 1)
    assert dropped == 1 and t1["det_mask"][0].tolist() == [1]
    np.testing.assert_array_equal(t1["det_heatmap"], t["det_heatmap"])   # no peak from the dropped box


def test_decoding_inverts_the_targets():
    rng = np.random.default_rng(0)
    rows = []
    for k in range(5):   # centres on distinct cells, apart enough for separate peaks
        rows.append([-6 + 3 * k + rng.uniform(0, 0.7), -4 + 2 * k + rng.uniform(0, 0.7), rng.normal(), 1.8, 4.2, 1.6,
                     rng.uniform(-3, 3), rng.normal(), rng.normal(), 8])
    b = _boxes(rows)
    cls = np.array([0, 1, 0, 1, 1])
    t, _ = assign_targets([b], [cls], GRID, 2, np.array([0, 0]), 8)
    # a perfect head: logits high exactly at the peaks, the targets as regression everywhere it matters
    logits = np.where(t["det_heatmap"] == 1.0, 4.0, -6.0)
    reg = np.zeros((1, GRID.ny * GRID.nx, 10), np.float32)
    reg[0, t["det_index"][0, :5]] = t["det_target"][0, :5]
    ((scores, ch, boxes),) = decode([jnp.asarray(logits)], [jnp.asarray(reg.reshape(1, GRID.ny, GRID.nx, 10))], GRID, 8)
    scores, ch, boxes = np.asarray(scores)[0], np.asarray(ch)[0], np.asarray(boxes)[0]
    top = scores > 0.5
    assert top.sum() == 5
    got = sorted(zip(boxes[top].tolist(), ch[top].tolist()))
    want = sorted(zip(np.c_[b.center, b.size, b.yaw, b.velocity].tolist(), cls.tolist()))
    for (gb, gc), (wb, wc) in zip(got, want):
        assert gc == wc
        np.testing.assert_allclose(gb[:6], wb[:6], atol=1e-4)
        assert np.cos(gb[6] - wb[6]) == pytest.approx(1.0, abs=1e-6)
        np.testing.assert_allclose(gb[7:], wb[7:], atol=1e-5)


def test_focal_loss_by_hand():
    # one peak predicted at p = 0.5, one negative at p = 0.5 with target 0.5: (log 2 / 4 + log 2 / 4 / 16) / 1
    logits = jnp.zeros((1, 1, 2, 1))
    target = jnp.array([[[[1.0], [0.5]]]])
    want = np.log(2) * 0.25 + np.log(2) * 0.25 * 0.5 ** 4
    assert float(focal_loss(logits, target)) == pytest.approx(want, rel=1e-5)


def test_regression_loss_is_a_mean_per_head_summed_over_the_heads():
    # OpenPCDet's CenterHead: per head, sum over its objects of the weighted L1 / their number;
    # the heads add. Head 0 holds two objects with error 1 and 3 on every channel, head 1 one
    # object with error 2: (10 + 30) / 2 + 20 = 40 at unit weights (a mean over all objects
    # would give 60 / 3 = 20); the weights scale the channels (0.2 on yaw's cos and sin)
    regs = [jnp.zeros((1, 2, 3, REG_DIMS)), jnp.zeros((1, 2, 3, REG_DIMS))]
    index = jnp.array([[0, 4, 5, 0]])
    group = jnp.array([[0, 0, 1, 0]])
    mask = jnp.array([[1.0, 1.0, 1.0, 0.0]])
    target = jnp.asarray(np.array([1.0, 3.0, 2.0, 100.0])[None, :, None] * np.ones((1, 4, REG_DIMS)))
    assert float(reg_loss(regs, index, group, mask, target, (1.0,) * REG_DIMS)) == pytest.approx(40.0)
    w = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2, 1.0, 1.0)
    assert float(reg_loss(regs, index, group, mask, target, w)) == pytest.approx(40.0 * 8.4 / 10)
    # a head without objects adds nothing, and the prediction is read from the object's own head
    regs[1] = regs[1].at[0, 1, 2].set(2.0)          # cell 5 of head 1 predicts the target
    assert float(reg_loss(regs, index, group, mask, target, (1.0,) * REG_DIMS)) == pytest.approx(20.0)


def test_scene_augmentation_keeps_points_in_their_boxes():
    from largead_jax.data import load_source
    import ml_collections as mlc

    f = load_source("synthetic:nuscenes_like", num_scenes=1, frames_per_scene=1, seed=4, cameras=False)[0]
    aug = mlc.ConfigDict(dict(flip_x=True, flip_y=True, rotation=np.pi, scale=(0.9, 1.1), translate_std=0.5))

    def margin(points, boxes):
        """(boxes, points) how far outside each box each point lies (negative: inside), in box units."""
        out = []
        for j in range(len(boxes)):
            d = points - boxes.center[j]
            c, s = np.cos(boxes.yaw[j]), np.sin(boxes.yaw[j])
            lx, ly = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
            w, l, h = boxes.size[j]
            out.append(np.maximum.reduce([np.abs(lx) / l, np.abs(ly) / w, np.abs(d[:, 2]) / h]) - 0.5)
        return np.array(out)

    before = margin(f.points, f.boxes)
    assert (before <= 1e-4).sum() > 500          # the LiDAR hits the objects' surfaces
    signs = set()
    for seed in range(8):       # both flips, each alone and none among the draws
        rng = np.random.default_rng(seed)
        p, b = D.augment_scene(f.points, f.boxes, rng, aug)
        x0, x1 = f.points - f.points.mean(0), p - p.mean(0)
        signs.add(int(np.sign(np.linalg.det(np.linalg.lstsq(x0, x1, rcond=None)[0]))))   # reflected or not
        np.testing.assert_allclose(margin(p, b), before, atol=1e-4)
        scale = (b.size / f.boxes.size)[:, 0]
        np.testing.assert_allclose(np.linalg.norm(b.velocity, axis=1), scale * np.linalg.norm(f.boxes.velocity, axis=1),
                                   rtol=1e-6, atol=1e-9)
    assert signs == {-1, 1}


def test_scored_boxes_stay_within_the_devkits_class_ranges():
    names = ("ignore", "car", "pedestrian", "traffic_cone", "cyclist")
    b = _boxes([[49, 0, 0, 2, 4, 1.5, 0, 0, 0, 1], [0, 51, 0, 2, 4, 1.5, 0, 0, 0, 1],     # car: 50 m
                [39, 0, 0, 1, 1, 2, 0, 0, 0, 2], [30, 30, 0, 1, 1, 2, 0, 0, 0, 2],       # pedestrian: 40 m
                [29, 0, 0, 1, 1, 1, 0, 0, 0, 3], [31, 0, 0, 1, 1, 1, 0, 0, 0, 3],        # traffic cone: 30 m
                [49, 0, 0, 1, 2, 2, 0, 0, 0, 4], [51, 0, 0, 1, 2, 2, 0, 0, 0, 4]])      # others: 50 m
    got = D.box_dicts("s", b, names, scores=np.ones(8))
    assert [(d["name"], d["center"][0]) for d in got] == [("car", 49), ("pedestrian", 39), ("traffic_cone", 29),
                                                          ("cyclist", 49)]
    assert all(d["score"] == 1.0 for d in got)


def test_class_groups_follow_centerpoint_and_keep_every_class():
    names = ("ignore", "car", "truck", "bus", "trailer", "ped", "cyclist")
    g = D.class_groups(names, (1, 2, 3, 4, 5, 6), (("car",), ("truck", "construction_vehicle"), ("bus", "trailer")))
    assert g == ((1,), (2,), (3, 4), (5,), (6,))


def test_detection_job_trains_predicts_and_resumes(tmp_path):
    """Two steps of CenterPoint on the VoxelNet from a prepared embedded scene, predictions in
    the metric's format, and a resumed run that continues from the checkpoint."""
    from largead_jax.data.sources import thing_classes
    from largead_jax.downstream.metrics import detection_scores
    from largead_jax.downstream.spec import DownstreamSpec
    from largead_jax.prepared.cache import PreparedSource
    from largead_jax.prepared.feature_stats import normalised_features
    from largead_jax.prepared.prepare import prepare

    c = _config("smoke")
    c.model.point_range = (-25.6, -25.6, -5.0, 25.6, 25.6, 3.0)
    c.data.sources.nuscenes_like.options.update(train_scenes=1, val_scenes=1, frames_per_scene=2)
    c.data.temporal.enabled = False
    c.data.prepare_workers = 1   # no forked pool under pytest (JAX is multithreaded)
    c.finetune.update(steps=2, checkpoint_every=1, batch_size=1)
    root = prepare(c, tmp_path)
    train = PreparedSource(root, "train", "synthetic:nuscenes_like")
    stats = train.stats()
    spec = DownstreamSpec.of(c, root)
    cn = spec.target.class_names
    task = D.DetTask(D.class_groups(cn, thing_classes("synthetic:nuscenes_like"), c.detection.groups),
                     BevGrid.of(c.model))
    assert task.grid.nx == task.grid.ny == 64 and task.grid.depth == 2
    b = D.DetLoader(c, cn, train, [0, 1], stats, task).batch(0)
    assert b.det_heatmap.shape == (1, 64, 64, len(task.channels)) and b.det_mask.sum() > 0
    once = D.train_detector(c, spec, train, [0, 1], stats, None, task, tmp_path / "wd", "t", progress=False, stop_after=1)
    full = D.train_detector(c, spec, train, [0, 1], stats, None, task, tmp_path / "wd", "t", progress=False)
    again = D.train_detector(c, spec, train, [0, 1], stats, None, task, tmp_path / "wd2", "t", progress=False)
    assert not np.allclose(np.asarray(once["params"]["neck"]["ConvBN2D_0"]["Conv_0"]["kernel"]),
                           np.asarray(full["params"]["neck"]["ConvBN2D_0"]["Conv_0"]["kernel"]))
    for leaf_a, leaf_b in zip(*(jax_leaves(v) for v in (full, again))):   # resumed == uninterrupted
        np.testing.assert_array_equal(leaf_a, leaf_b)
    c.detection.score_threshold = 0.0
    pred = D.DetPredictor(c, task, full)
    f = train[0]
    boxes, scores = pred.predict(f.points, normalised_features(f, stats, tuple(c.model.in_features)))
    assert len(boxes) == len(scores) > 0 and np.isfinite(boxes.center).all() and (boxes.size > 0).all()
    r = detection_scores(D.box_dicts(f.item, f.boxes, cn), D.box_dicts(f.item, boxes, cn, scores),
                         [cn[k] for k in task.channels])
    assert 0.0 <= r["mAP"] <= 1.0 and 0.0 <= r["NDS"] <= 1.0


def _config(arg):
    from pathlib import Path

    from largead_jax.common.cli import config_from_file

    return config_from_file(f"configs/detection.py:{arg}" if arg else "configs/detection.py", Path(__file__).parents[1])


def jax_leaves(tree):
    import jax

    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def test_detection_table_pairs_the_two_models_of_each_seed(tmp_path, capsys):
    import json

    from largead_jax.common.cli import load_module

    mod = load_module(Path(__file__).parents[1] / "experiments" / "detection_table.py")
    # seed 0: pretrained 0.30 / random 0.10; seed 1: 0.20 / 0.10 (mAP); NDS all 0.5
    for k, (p, r) in enumerate([(0.30, 0.10), (0.20, 0.10)]):
        d = tmp_path / f"det_{k}"
        d.mkdir()
        models = {"pretrained@5%": {"mAP": p, "NDS": 0.5}, "random_init@5%": {"mAP": r, "NDS": 0.5}}
        (d / "eval.json").write_text(json.dumps({"models": models}))
    rows, cols = mod.per_seed([tmp_path / "det_0", tmp_path / "det_1"])
    assert cols == ["mAP @ 5%", "NDS @ 5%"]
    assert rows["pretrained"]["mAP @ 5%"] == pytest.approx({0: 30.0, 1: 20.0})
    mod.main([str(tmp_path / "det_0"), str(tmp_path / "det_1")])
    out = capsys.readouterr().out
    # mean 25, sd 7.07; paired differences 20 and 10: mean 15, t(0.975, 1) = 12.706, half = 12.706 * 7.07 / sqrt 2
    assert "| pretrained | 25.00 ± 7.07 (n=2)<br>Δ +15.00 [-48.53, +78.53]" in out
    assert "| random init | 10.00 ± 0.00 (n=2)" in out
    with pytest.raises(FileNotFoundError, match="no detection result"):
        mod.per_seed([tmp_path / "missing"])


def test_detection_picture_draws_only_predictions_above_its_score(tmp_path):
    import cv2

    from largead_jax.data import load_source
    from largead_jax.viz.prediction import PRED_RED, detection_bev

    f = load_source("synthetic:nuscenes_like", num_scenes=1, frames_per_scene=1, seed=4, cameras=False)[0]
    pred = Boxes(np.array([[5.0, 5.0, 0.0], [-8.0, 3.0, 0.0]]), np.array([[2.0, 4.5, 1.6]] * 2), np.zeros(2),
                 np.zeros((2, 2)), np.zeros(2, np.int64), np.arange(1, 3))

    def red_pixels(**kw):
        img = cv2.imread(str(detection_bev(f, pred, tmp_path / "p.png", **kw)))[..., ::-1]
        return int(np.all(img == PRED_RED, axis=-1).sum())

    both, one, none = red_pixels(), red_pixels(scores=np.array([0.9, 0.2]), min_score=0.3), \
        red_pixels(scores=np.array([0.9, 0.2]), min_score=0.95)
    assert none == 0 and 0 < one < both


def test_predicted_attributes_follow_openpcdets_rule():
    from largead_jax.downstream.attributes import predicted_attribute as attr

    # moving (> 0.2 m/s): vehicles and two-wheelers by kind; pedestrians keep their default
    assert attr("car", (0.3, 0.0)) == "vehicle.moving" and attr("trailer", (0.0, -1.0)) == "vehicle.moving"
    assert attr("bicycle", (1.0, 1.0)) == "cycle.with_rider" and attr("pedestrian", (1.0, 0.0)) == "pedestrian.moving"
    # still: pedestrians stand, buses stop, the rest take nuScenes' most frequent attribute
    assert attr("pedestrian", (0.1, 0.1)) == "pedestrian.standing" and attr("bus", (0.0, 0.0)) == "vehicle.stopped"
    assert attr("car", (0.1, 0.1)) == "vehicle.parked" and attr("motorcycle", (0.0, 0.0)) == "cycle.without_rider"
    assert attr("bus", (5.0, 0.0)) == "vehicle.moving" and attr("barrier", (3.0, 0.0)) == ""
    assert attr("car", (np.nan, np.nan)) == "vehicle.parked"             # no velocity: still


def test_attribute_error_scores_the_predicted_attributes():
    from largead_jax.downstream.metrics import detection_scores

    # ground truth: a moving car and a parked one; the predictions' speeds give their attributes
    import dataclasses

    two = _boxes([[0, 0, 0, 2, 4, 1.5, 0, 5, 0, 0], [10, 0, 0, 2, 4, 1.5, 0, 0, 0, 0]])
    gt = [D.box_dicts("s", dataclasses.replace(two, attribute=np.array(["vehicle.moving", "vehicle.parked"])), ["car"])]
    right = D.box_dicts("s", _boxes([[0, 0, 0, 2, 4, 1.5, 0, 5, 0, 0], [10, 0, 0, 2, 4, 1.5, 0, 0, 0, 0]]), ["car"],
                        np.array([0.9, 0.8]))
    wrong = D.box_dicts("s", _boxes([[0, 0, 0, 2, 4, 1.5, 0, 0, 0, 0], [10, 0, 0, 2, 4, 1.5, 0, 5, 0, 0]]), ["car"],
                        np.array([0.9, 0.8]))
    assert [p["attribute"] for p in right] == ["vehicle.moving", "vehicle.parked"]
    assert detection_scores(gt[0], right, ["car"])["mAAE"] == pytest.approx(0.0)
    assert detection_scores(gt[0], wrong, ["car"])["mAAE"] == pytest.approx(1.0)


def test_cbgs_resamples_scans_towards_equal_classes_by_hand():
    from largead_jax.downstream.cbgs import cbgs_indices

    # cars in scans 0-2, a truck in scan 3 (with a car): listed 4 + 1 = 5 times; shares 0.8 / 0.2;
    # with K = 2 classes: int(4 * 0.5 / 0.8) = 2 car scans, int(1 * 0.5 / 0.2) = 2 truck scans
    scans = [[0], [0], [0], [0, 1]]
    idx = cbgs_indices(scans, (0, 1, 2), np.random.default_rng(0))            # class 2: no scan, left out
    frac = 1 / 3
    want = int(4 * frac / 0.8) + int(1 * frac / 0.2)
    assert len(idx) == want == 1 + 1
    idx = cbgs_indices(scans, (0, 1), np.random.default_rng(0))
    assert len(idx) == 4 and (idx[2:] == 3).all() and set(idx[:2]) <= {0, 1, 2, 3}
    with pytest.raises(ValueError, match="no training scan"):
        cbgs_indices([[], []], (0, 1), np.random.default_rng(0))


def test_ground_truth_sampling_pastes_free_boxes_with_their_points_by_hand():
    import dataclasses

    from largead_jax.data.frame import Frame
    from largead_jax.downstream.gt_sampling import build_database, paste, points_in_box

    rng = np.random.default_rng(0)
    names = ("ignore", "car", "pedestrian")

    def scan(rows, fill):
        """A flat scan with `fill` points inside each box (rows of _boxes)."""
        b = _boxes(rows)
        pts = [rng.uniform(-20, 20, (300, 3)) * [1, 1, 0] - [0, 0, 5]]     # a ground below every box
        for j in range(len(b)):
            pts.append(b.center[j] + rng.uniform(-0.4, 0.4, (fill, 3)) * [b.size[j, 1], b.size[j, 0], b.size[j, 2]])
        p = np.concatenate(pts).astype(np.float32)
        return Frame(points=p, features=p[:, :1] * 0 + 7, cameras=[], pose=np.eye(4), timestamp=0.0, source="s",
                     boxes=b)

    # the database: a car at (10, 0) with 20 points, a car at (0, 0.5) (where the scene's car is),
    # a car with 3 points (below min_points), a pedestrian (not asked for)
    rec = [scan([[10, 0, 0, 2, 4, 1.5, 0, 0, 0, 1]], 20), scan([[0, 0.5, 0, 2, 4, 1.5, 0.3, 0, 0, 1]], 20),
           scan([[-10, 0, 0, 2, 4, 1.5, 0, 0, 0, 1]], 3), scan([[5, 5, 0, 0.6, 0.6, 1.7, 0, 0, 0, 2]], 20)]
    db = build_database(rec, names, {1, 2}, min_points=5)
    assert len(db["car"]) == 2 and len(db["pedestrian"]) == 1
    scene = scan([[0, 0, 0, 2, 4, 1.5, 0, 0, 0, 1]], 30)
    extra = (np.array([10.0, 0, 0]) + rng.uniform(-0.3, 0.3, (10, 3))).astype(np.float32)   # where a car will go
    scene = dataclasses.replace(scene, points=np.r_[scene.points, extra], features=np.r_[scene.features, extra[:, :1]])
    # SAMPLE_GROUPS car: 3 with the scene's one -> two wanted; the one at (0, 0.5) collides
    for seed in range(3):
        p, f, b = paste(scene.points, scene.features, scene.boxes, db, names, {"car": 3}, np.random.default_rng(seed))
        assert len(b) == 2 and np.allclose(b.center[1], [10, 0, 0])
        inside = points_in_box(p, b.center[1], b.size[1], b.yaw[1])
        assert inside.sum() == 20 and np.isin(p[inside], rec[0].points).all()     # its recorded points, only
        assert len(p) == len(scene.points) - 10 + 20                               # the scan's own points there go
        assert f.shape == (len(p), 1)
    # a scene that already holds its count gets nothing
    p, f, b = paste(scene.points, scene.features, scene.boxes, db, names, {"car": 1}, rng)
    assert len(b) == 1 and len(p) == len(scene.points)
