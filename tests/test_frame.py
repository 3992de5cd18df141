import numpy as np
import pytest

from largead_jax.data import Camera, Frame, load_source


def _frame(**kw):
    base = dict(points=np.zeros((4, 3)), features=np.zeros((4, 1)), cameras=[], pose=np.eye(4), timestamp=0.0,
                source="x")
    base.update(kw)
    return Frame(**base)


def test_bad_frames_are_refused_with_a_reason():
    with pytest.raises(ValueError, match="NaN"):
        _frame(points=np.array([[0, 0, np.nan]] * 4))
    with pytest.raises(ValueError, match=r"\(N,3\)"):
        _frame(points=np.zeros((4, 2)))
    with pytest.raises(ValueError, match="features have 3 rows"):
        _frame(features=np.zeros((3, 1)))
    with pytest.raises(ValueError, match="labels shape"):
        _frame(labels=np.zeros(5))
    with pytest.raises(ValueError, match="pose"):
        _frame(pose=np.eye(3))


def test_bad_cameras_are_refused():
    with pytest.raises(ValueError, match="empty image"):
        Camera("c", np.zeros((0, 4, 3), np.uint8), np.eye(3), np.eye(4))
    with pytest.raises(ValueError, match="uint8"):
        Camera("c", np.zeros((4, 4, 3), np.float32), np.eye(3), np.eye(4))
    with pytest.raises(ValueError, match="K"):
        Camera("c", np.zeros((4, 4, 3), np.uint8), np.eye(4), np.eye(4))
    with pytest.raises(ValueError, match="NaN"):
        Camera("c", np.zeros((4, 4, 3), np.uint8), np.eye(3), np.full((4, 4), np.nan))


def test_load_source_errors():
    with pytest.raises(ValueError, match="unknown source"):
        load_source("nope")
    with pytest.raises(ValueError, match="unknown synthetic profile"):
        load_source("synthetic:nope")
    with pytest.raises(ValueError, match="split"):
        load_source("synthetic:kitti_like", split="dev")
    src = load_source("synthetic:kitti_like", num_scenes=1, frames_per_scene=2, cameras=False)
    with pytest.raises(IndexError):
        src[2]
    assert src[-1].index == 1


def test_boxes_are_checked():
    from largead_jax.data import Boxes

    good = dict(center=[[1, 2, 3]], size=[[2, 4, 1.5]], yaw=[0.1], velocity=[[np.nan, np.nan]], cls=[8], instance=[3])
    assert len(Boxes(**good)) == 1
    with pytest.raises(ValueError, match="sizes must be > 0"):
        Boxes(**dict(good, size=[[2, -4, 1.5]]))
    with pytest.raises(ValueError, match="non-finite"):
        Boxes(**dict(good, center=[[np.inf, 0, 0]]))
