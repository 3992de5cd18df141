"""Rotated bird's-eye-view IoU by hand and against point sampling, and the greedy NMS's order,
threshold and caps."""
import numpy as np
import pytest

from largead_jax.downstream.box_nms import bev_corners, rotated_iou, rotated_nms


def _corners(x, y, length, width, yaw):
    return bev_corners(np.array([[x, y]], float), np.array([length]), np.array([width]), np.array([yaw]))[0]


def test_rotated_iou_by_hand():
    sq = _corners(0, 0, 2, 2, 0)
    assert rotated_iou(sq, sq) == pytest.approx(1.0)
    assert rotated_iou(sq, _corners(1, 0, 2, 2, 0)) == pytest.approx(2 / 6)        # overlap 1 x 2 of union 6
    assert rotated_iou(sq, _corners(3, 0, 2, 2, 0)) == 0.0
    # a square and itself turned 45 degrees share a regular octagon of area 8 (sqrt 2 - 1)
    octagon = 8 * (np.sqrt(2) - 1)
    assert rotated_iou(sq, _corners(0, 0, 2, 2, np.pi / 4)) == pytest.approx(octagon / (8 - octagon))
    # a 4 x 1 box crossed by itself turned 90 degrees: a 1 x 1 overlap of union 7
    assert rotated_iou(_corners(0, 0, 4, 1, 0), _corners(0, 0, 4, 1, np.pi / 2)) == pytest.approx(1 / 7)
    # the length lies along the heading
    c = _corners(0, 0, 4, 1, np.pi / 2)
    assert np.ptp(c[:, 1]) == pytest.approx(4) and np.ptp(c[:, 0]) == pytest.approx(1)


def _inside(p, corners):
    n = len(corners)
    ok = np.ones(len(p), bool)
    for i in range(n):
        a, b = corners[i], corners[(i + 1) % n]
        ok &= (b[0] - a[0]) * (p[:, 1] - a[1]) - (b[1] - a[1]) * (p[:, 0] - a[0]) >= 0
    return ok


def test_rotated_iou_equals_point_sampling_on_random_pairs():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-4, 4, (400_000, 2))
    for _ in range(12):
        a = _corners(*rng.uniform(-1, 1, 2), *rng.uniform(0.5, 4, 2), rng.uniform(-np.pi, np.pi))
        b = _corners(*rng.uniform(-1, 1, 2), *rng.uniform(0.5, 4, 2), rng.uniform(-np.pi, np.pi))
        ia, ib = _inside(pts, a), _inside(pts, b)
        sampled = (ia & ib).sum() / max((ia | ib).sum(), 1)
        assert rotated_iou(a, b) == pytest.approx(sampled, abs=0.01)
        assert rotated_iou(a, b) == pytest.approx(rotated_iou(b, a), abs=1e-12)


def _box(x, y, yaw=0.0, w=2.0, length=4.0):
    return [x, y, 0.0, w, length, 1.5, yaw, 0.0, 0.0]


def test_nms_keeps_the_best_of_each_overlapping_group_and_respects_the_caps():
    boxes = np.array([_box(0, 0), _box(0.5, 0), _box(10, 0), _box(10, 0.3, 0.2), _box(0, 1.5)])
    scores = np.array([0.5, 0.9, 0.8, 0.3, 0.6])
    # 0 and 1 are 0.5 m apart along their length: IoU 7 / 9 > 0.2, the better one (1) stays;
    # box 4 overlaps box 1 by 3.5 x 0.5 m (IoU 1.75 / 14.25 = 0.12) and survives; 3 is 2's twin
    assert rotated_nms(boxes, scores, 0.2, 1000, 83).tolist() == [1, 2, 4]
    assert rotated_nms(boxes, scores, 0.05, 1000, 83).tolist() == [1, 2]          # 0.12 > 0.05
    assert rotated_nms(boxes, scores, 0.2, 1000, 2).tolist() == [1, 2]            # post_max
    assert rotated_nms(boxes, scores, 0.2, 2, 83).tolist() == [1, 2]              # pre_max: only the top two
    assert rotated_nms(boxes, scores, 1.0, 1000, 83).tolist() == [1, 2, 4, 0, 3]  # nothing exceeds IoU 1
