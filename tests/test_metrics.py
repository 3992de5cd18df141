import numpy as np
import pytest

from largead_jax.downstream.probe import ProbeSpec, predict, train_classifier
from largead_jax.downstream.metrics import confusion_matrix, iou_per_class, miou


def test_confusion_matrix_and_iou_by_hand():
    label = np.array([0, 1, 1, 2, 2, 2, 3])
    pred = np.array([1, 1, 2, 2, 2, 1, 3])
    conf = confusion_matrix(pred, label, 4)
    expect = np.zeros((4, 4), int)
    for l, p in zip(label, pred):
        expect[l, p] += 1
    np.testing.assert_array_equal(conf, expect)
    # ignore class 0 removed: class 1 TP=1, FP=1 (from class 2), FN=1 -> 1/3; class 2 TP=2, FP=1, FN=1 -> 1/2
    m, iou = miou(conf, ignore_index=0)
    np.testing.assert_allclose(iou, [1 / 3, 1 / 2, 1.0])
    assert m == pytest.approx((1 / 3 + 1 / 2 + 1) / 3)


def test_absent_classes_are_left_out_of_the_mean():
    conf = confusion_matrix(np.array([1, 1]), np.array([1, 1]), 4)
    iou = iou_per_class(conf)
    assert iou[1] == 1.0 and np.isnan(iou[2]) and np.isnan(iou[3])
    assert miou(conf)[0] == 1.0


def test_bad_labels_are_refused():
    with pytest.raises(ValueError, match="outside"):
        confusion_matrix(np.array([0, 5]), np.array([0, 1]), 4)
    with pytest.raises(ValueError, match="predictions"):
        confusion_matrix(np.array([0]), np.array([0, 1]), 4)


def test_probe_classifier_separates_separable_features_and_never_predicts_ignore():
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(4, 6)) * 4
    labels = rng.integers(0, 4, 2000)
    feats = centres[labels] + rng.normal(size=(2000, 6)) * 0.3
    clf, history = train_classifier([feats.astype(np.float32)], [labels], ProbeSpec(4, steps=200, lr=5e-2, check_every=20))
    pred = predict(clf, feats)
    assert history[-1][1] < history[0][1] and all(s % 20 == 0 for s, _ in history)
    assert (pred != 0).all()
    keep = labels != 0
    assert (pred[keep] == labels[keep]).mean() > 0.97


def test_probe_stops_on_a_plateau_and_not_before():
    """Separable classes: the training loss keeps falling, so the probe runs its steps; a task
    it cannot learn (random labels) plateaus at once, and the probe stops after `patience` checks."""
    rng = np.random.default_rng(1)
    feats = rng.normal(size=(3000, 4)).astype(np.float32)
    noise = rng.integers(1, 4, 3000)
    _, h = train_classifier([feats], [noise], ProbeSpec(4, steps=2000, lr=5e-2, check_every=50, tolerance=1e-3, patience=2))
    assert len(h) < 12 and h[-1][0] < 600  # stopped early, on a plateau
    best = min(v for _, v in h)
    assert all(v > best * (1 - 1e-3) for _, v in h[-2:])  # the last `patience` checks gained nothing
    sep = (feats[:, 0] > 0).astype(np.int64) + 1
    _, h2 = train_classifier([feats * 0.05], [sep], ProbeSpec(4, steps=400, lr=1e-2, check_every=50, tolerance=1e-3, patience=2))
    assert h2[-1][0] == 400 and h2[-1][1] < h2[0][1]  # still improving: ran to the cap


def _scan(parts):
    """Concatenate (n, pred_sem, pred_inst, gt_sem, gt_inst) runs into one scan's four arrays."""
    cols = [np.concatenate([np.full(n, v) for n, *vals in parts for v in [vals[i]]]) for i in range(4)]
    return cols


def test_panoptic_scores_by_hand():
    from largead_jax.downstream.metrics import panoptic_scores

    ROAD, CAR = 1, 2  # classes: 0 ignore, 1 road (stuff), 2 car (thing)
    kw = dict(num_classes=3, ignore=(0,), things=(CAR,), min_points=30)
    # a perfect scan: road, and two cars; ignored points predicted anything count for nothing
    perfect = _scan([(200, ROAD, 0, ROAD, 0), (100, CAR, 1, CAR, 7), (50, CAR, 2, CAR, 9), (20, CAR, 5, 0, 0)])
    r = panoptic_scores(*[[a] for a in perfect], **kw)
    assert r["PQ"] == r["SQ"] == r["RQ"] == r["PQ_dagger"] == 1.0 and r["mIoU"] == 1.0
    # a split car: 100 true points predicted as 60 + 40 -> TP at IoU 0.6, the 40 an FP (>= 30)
    split = _scan([(200, ROAD, 0, ROAD, 0), (60, CAR, 1, CAR, 7), (40, CAR, 2, CAR, 7)])
    c = panoptic_scores(*[[a] for a in split], **kw)["per_class"][CAR]
    assert (c["TP"], c["FP"], c["FN"]) == (1, 1, 0)
    np.testing.assert_allclose([c["SQ"], c["RQ"], c["PQ"]], [0.6, 1 / 1.5, 0.4])
    # a merged pair: two cars of 50 predicted as one of 100 -> IoU 0.5 each, not > 0.5: 0 TP, 2 FN, 1 FP
    merged = _scan([(200, ROAD, 0, ROAD, 0), (50, CAR, 3, CAR, 1), (50, CAR, 3, CAR, 2)])
    c = panoptic_scores(*[[a] for a in merged], **kw)["per_class"][CAR]
    assert (c["TP"], c["FP"], c["FN"], c["PQ"]) == (0, 1, 2, 0.0)
    # a small unmatched prediction (10 road points called a car) is under min_points: no FP; the
    # road segment loses 10 of 200 points: TP at IoU 190/200
    small = _scan([(190, ROAD, 0, ROAD, 0), (10, CAR, 4, ROAD, 0), (100, CAR, 1, CAR, 7)])
    r = panoptic_scores(*[[a] for a in small], **kw)
    road, car = r["per_class"][ROAD], r["per_class"][CAR]
    assert (car["TP"], car["FP"], car["FN"]) == (1, 0, 0) and (road["TP"], road["FP"], road["FN"]) == (1, 0, 0)
    np.testing.assert_allclose(road["SQ"], 0.95)
    assert car["SQ"] == 1.0  # the 10 points are a segment of their own (instance 4), not part of car 1
    # PQ_dagger: the stuff class's IoU (semantic: road 190 / 200) in place of its PQ
    np.testing.assert_allclose(r["PQ_dagger"], (road["IoU"] + car["PQ"]) / 2)
    np.testing.assert_allclose(road["IoU"], 190 / 200)
    # over two scans the counts add up
    two = panoptic_scores(*[[a, b] for a, b in zip(split, merged)], **kw)["per_class"][CAR]
    assert (two["TP"], two["FP"], two["FN"]) == (1, 2, 2)


def test_panoptic_bad_arguments_are_refused():
    from largead_jax.downstream.metrics import panoptic_scores

    kw = dict(num_classes=3, things=(2,))
    sem, inst = np.array([1, 2]), np.array([0, 1])
    with pytest.raises(ValueError, match="gt_inst gives instance ids to stuff points"):
        panoptic_scores([sem], [inst], [sem], [np.array([4, 1])], **kw)
    with pytest.raises(ValueError, match="pred_sem has class 5"):
        panoptic_scores([np.array([1, 5])], [inst], [sem], [inst], **kw)
    with pytest.raises(ValueError, match="arrays of 2, 2, 2, 3 points"):
        panoptic_scores([sem], [inst], [sem], [np.array([0, 1, 1])], **kw)


def _det(sample="s0", name="car", center=(10.0, 0.0, 0.0), size=(2.0, 4.5, 1.6), yaw=0.3, velocity=(1.0, 0.0),
         attribute="vehicle.moving", score=None):
    b = dict(sample=sample, name=name, center=center, size=size, yaw=yaw, velocity=velocity, attribute=attribute)
    if score is not None:
        b["score"] = score
    return b


def test_detection_scores_by_hand():
    from largead_jax.downstream.metrics import detection_scores

    gt = [_det()]
    perfect = detection_scores(gt, [_det(score=0.9)], ["car"])
    np.testing.assert_allclose([perfect["mAP"], perfect["NDS"]], [1.0, 1.0])
    assert all(v == 0.0 for v in perfect["tp_errors"]["car"].values())
    # 1.5 m off: a match at 2 and 4 m, none at 0.5 and 1 m; the translation error is 1.5 (score 0)
    off = detection_scores(gt, [_det(center=(11.5, 0.0, 0.0), score=0.9)], ["car"])
    np.testing.assert_allclose([off["AP"]["car"][d] for d in (0.5, 1.0, 2.0, 4.0)], [0, 0, 1, 1])
    np.testing.assert_allclose(off["mAP"], 0.5)
    np.testing.assert_allclose(off["mATE"], 1.5)
    np.testing.assert_allclose(off["NDS"], (5 * 0.5 + 0 + 4 * 1.0) / 10)
    # a duplicate: the second box is a false positive at recall 1 -> precision 0.5 at the last point
    dup = detection_scores(gt, [_det(score=0.9), _det(score=0.8)], ["car"])
    want = (89 * (1 - 0.1) + (0.5 - 0.1)) / 90 / (1 - 0.1)
    np.testing.assert_allclose(dup["AP"]["car"][2.0], want)
    # a class with ground truth and no predictions: AP 0 and every TP error 1 in the means
    miss = detection_scores(gt + [_det(name="pedestrian", center=(0, 5, 0), size=(0.6, 0.6, 1.7))],
                            [_det(score=0.9)], ["car", "pedestrian"])
    np.testing.assert_allclose([miss["mAP"], miss["mATE"]], [0.5, 0.5])
    assert miss["tp_errors"]["pedestrian"]["trans_err"] == 1.0
    # scale: boxes aligned at their centres, IoU of 2 x 4.5 x 1.6 with 2 x 4.5 x 0.8 is 0.5
    sc = detection_scores(gt, [_det(size=(2.0, 4.5, 0.8), score=0.9)], ["car"])
    np.testing.assert_allclose(sc["mASE"], 0.5)
    # orientation over the class's period (pi for barriers), velocity, attribute
    ori = detection_scores([_det(name="barrier", yaw=0.1)], [_det(name="barrier", yaw=0.1 + np.pi, score=0.5)],
                           ["barrier"])
    assert abs(ori["mAOE"]) < 1e-9 and np.isnan(ori["tp_errors"]["barrier"]["vel_err"])
    # a car back to front: the devkit's error is pi; the period-pi diagnostic calls it 0, and NDS
    # ignores the diagnostic
    flip = detection_scores(gt, [_det(yaw=gt[0]["yaw"] + np.pi + 0.2, score=0.9)], ["car"])
    same = detection_scores(gt, [_det(yaw=gt[0]["yaw"] + 0.2, score=0.9)], ["car"])
    np.testing.assert_allclose([flip["mAOE"], flip["mAOE_pi"], same["mAOE_pi"]], [np.pi - 0.2, 0.2, 0.2], atol=1e-9)
    assert flip["NDS"] < same["NDS"]
    v = detection_scores(gt, [_det(velocity=(4.0, 4.0), attribute="vehicle.parked", score=0.9)], ["car"])
    np.testing.assert_allclose([v["mAVE"], v["mAAE"]], [5.0, 1.0])
    # no predictions at all: every AP 0, every error 1, NDS 0
    empty = detection_scores(gt, [], ["car"])
    assert empty["mAP"] == 0.0 and empty["NDS"] == 0.0 and empty["mATE"] == 1.0


def test_detection_bad_boxes_are_refused():
    from largead_jax.downstream.metrics import detection_scores

    with pytest.raises(ValueError, match=r"gt\[0\]: non-finite values or a size <= 0"):
        detection_scores([_det(size=(2.0, -1.0, 1.0))], [], ["car"])
    with pytest.raises(ValueError, match=r"pred\[0\]: non-finite"):
        detection_scores([_det()], [_det(center=(np.nan, 0, 0), score=0.3)], ["car"])
    with pytest.raises(ValueError, match="unknown classes \\['bus'\\]"):
        detection_scores([_det()], [_det(name="bus", score=0.3)], ["car"])
    with pytest.raises(ValueError, match="score"):
        detection_scores([_det()], [_det()], ["car"])
