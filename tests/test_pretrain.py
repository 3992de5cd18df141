import json

import jax
import numpy as np
import pytest

from largead_jax.train.loader import PretrainLoader, resize_camera
from largead_jax.train.pretrain import pretrain
from largead_jax.data.projection import project_points


def _cfg(tiny_prepared, **pretrain):
    c, root = tiny_prepared
    c = c.copy_and_resolve_references()
    c.pretrain.update(**pretrain)
    return c


def test_loader_batches_are_static_deterministic_and_pairs_stay_right(tiny_prepared):
    c = _cfg(tiny_prepared)
    ld = PretrainLoader(c, c.data.dataset_dir)
    a, b = ld.batch(3), ld.batch(3)
    for k in a:
        if not k.startswith("_"):
            np.testing.assert_array_equal(a[k], b[k])
    other = ld.batch(4)
    assert {k: v.shape for k, v in a.items() if not k.startswith("_")} == \
        {k: v.shape for k, v in other.items() if not k.startswith("_")}
    assert a["images"].shape == (2, 48, 80, 3) and a["pixel_sp"].shape == (2, 48, 80)
    # point superpoint ids refer to superpixels of their own image slot
    S = ld.smax
    for slot in range(2):
        pts = a["point_sp"][a["point_batch"] == slot]
        ok = pts[pts >= 0]
        assert ((ok // S) == slot).all()
        assert set(np.unique(ok)) <= set(np.unique(a["pixel_sp"][slot]))


def test_resized_intrinsics_keep_pixels_on_the_same_surface(tiny_prepared):
    c, root = tiny_prepared
    from largead_jax.data.cache import PreparedSource

    src = PreparedSource(root, "train", "synthetic:nuscenes_like")
    f = src[0]
    cam = f.cameras[0]
    img, sem, K = resize_camera(cam.image, cam.semantic, cam.K, (90, 160))
    idx, pix, _, _ = project_points(f.points, K, cam.T_cam_lidar, (90, 160))
    assert (f.labels[idx] == sem[pix[:, 0], pix[:, 1]]).mean() > 0.8


def test_pretrain_runs_logs_and_learns(tiny_prepared, tmp_path):
    c = _cfg(tiny_prepared, steps=6, lr=3e-3)
    state, last = pretrain(c, tmp_path, progress=False)
    lines = [json.loads(ln) for ln in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [1, 2, 3, 4, 5, 6]
    assert all(np.isfinite(r["loss_vfm"]) and r["dropped_superpixels"] == 0 for r in lines)
    assert int(state["step"]) == 6 and sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["4", "6"]


def test_killed_and_resumed_run_ends_like_an_uninterrupted_one(tiny_prepared, tmp_path):
    c = _cfg(tiny_prepared, steps=4)
    full, _ = pretrain(c, tmp_path / "a", progress=False)
    pretrain(c, tmp_path / "b", progress=False, stop_after=3)  # "killed" after step 3, checkpoint at 2
    resumed, _ = pretrain(c, tmp_path / "b", progress=False)
    for x, y in zip(jax.tree_util.tree_leaves(full), jax.tree_util.tree_leaves(resumed)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    steps = [json.loads(ln)["step"] for ln in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]  # the re-done step 3 is logged once


def test_superpixel_capacity_overflow_is_counted(tiny_prepared):
    c = _cfg(tiny_prepared, max_superpixels_per_image=4)
    b = PretrainLoader(c, c.data.dataset_dir).batch(0)
    assert b["_stats"]["dropped_superpixels"] > 0
    assert b["pixel_sp"].max() < 2 * 4


def test_unknown_feature_is_refused(tiny_prepared):
    c = _cfg(tiny_prepared)
    c.model.in_features = ("elongation",)
    with pytest.raises(ValueError, match="elongation"):
        PretrainLoader(c, c.data.dataset_dir)
