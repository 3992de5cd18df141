import numpy as np
import pytest

from largead_jax.eval.linear_probe import predict, train_classifier
from largead_jax.eval.metrics import confusion_matrix, iou_per_class, miou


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
    clf = train_classifier([feats.astype(np.float32)], [labels], 4, steps=200, lr=5e-2)
    pred = predict(clf, feats)
    assert (pred != 0).all()
    keep = labels != 0
    assert (pred[keep] == labels[keep]).mean() > 0.97
