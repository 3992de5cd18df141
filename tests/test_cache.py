import json

import ml_collections as mlc
import numpy as np
import pytest

from largead_jax.defaults import base_config, synthetic_source
from largead_jax.data import load_source
from largead_jax.prepared import cache
from largead_jax.prepared.prepare import is_prepared, prepare
from largead_jax.superpixels.kinds import image_seed
from largead_jax.superpixels.simulated_vfm import simulated_vfm
from largead_jax.superpixels.slic import slic_superpixels


def _frames_equal(a, b):
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.features, b.features)
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.instances, b.instances)
    np.testing.assert_array_equal(a.pose, b.pose)
    assert (a.timestamp, a.source, a.sequence, a.index, a.feature_names) == (
        b.timestamp, b.source, b.sequence, b.index, b.feature_names)
    assert [c.name for c in a.cameras] == [c.name for c in b.cameras]
    assert (a.boxes is None) == (b.boxes is None)
    if a.boxes is not None:
        for f in ("center", "size", "yaw", "velocity", "cls", "instance"):
            np.testing.assert_array_equal(getattr(a.boxes, f), getattr(b.boxes, f))
    for ca, cb in zip(a.cameras, b.cameras):
        for f in ("image", "K", "T_cam_lidar", "semantic", "instance", "part"):
            np.testing.assert_array_equal(getattr(ca, f), getattr(cb, f))


def _config(frames=2):
    c = base_config()
    c.data.sources = mlc.ConfigDict(dict(k=synthetic_source("kitti_like", 1, 1, frames)))
    c.data.prepare_workers = 1
    return c


def test_frame_bytes_roundtrip_exact():
    f = load_source("synthetic:kitti_like", num_scenes=1, frames_per_scene=1)[0]
    _frames_equal(f, cache.frame_from_bytes(cache.frame_to_bytes(f)))


def test_superpixel_png_roundtrip_beyond_255():
    ids = np.arange(-1, 999).reshape(20, 50).astype(np.int32)
    np.testing.assert_array_equal(cache.ids_from_png(cache.ids_to_png(ids)), ids)


def test_prepare_roundtrip_resume_and_stats(tmp_path):
    config = _config()
    config.data.image_max_pixels = 0   # full resolution: the raw frames back bit for bit
    root = prepare(config, tmp_path, progress=False)
    assert is_prepared(config, tmp_path)
    src = cache.PreparedSource(root, "train", "synthetic:kitti_like")
    raw = load_source("synthetic:kitti_like", split="train", num_scenes=1, frames_per_scene=2)
    assert len(src) == 2
    for i in range(2):
        _frames_equal(src[i], raw[i])
        maps, classes = src.superpixels(i, "slic")
        np.testing.assert_array_equal(maps[0], slic_superpixels(raw[i].cameras[0].image))
        maps, classes = src.superpixels(i, "seem")
        m, c = simulated_vfm(raw[i].cameras[0], "seem", image_seed(raw[i], raw[i].cameras[0]))
        np.testing.assert_array_equal(maps[0], m)
        np.testing.assert_array_equal(classes[0], c)
    stats = src.stats()
    feats = np.concatenate([raw[i].features for i in range(2)])
    np.testing.assert_allclose(stats["mean"], feats.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats["std"], feats.std(0), rtol=1e-4)
    # resume: finished items are not rewritten; a lost done record is redone
    d = cache.source_dir(root, "synthetic:kitti_like", "train")
    frame_file = d / "frames" / "train-0000_000000.npz"
    mtime = frame_file.stat().st_mtime_ns
    (d / "done" / "train-0000_000001.json").unlink()
    assert not is_prepared(config, tmp_path)
    prepare(config, tmp_path, progress=False)
    assert frame_file.stat().st_mtime_ns == mtime
    assert (d / "done" / "train-0000_000001.json").exists()


def test_truncated_or_corrupted_cache_names_the_file(tmp_path):
    root = prepare(_config(1), tmp_path, progress=False, splits=("train",))
    src = cache.PreparedSource(root, "train", "synthetic:kitti_like")
    d = cache.source_dir(root, "synthetic:kitti_like", "train")
    frame_file = d / "frames" / "train-0000_000000.npz"
    data = frame_file.read_bytes()
    frame_file.write_bytes(data[: len(data) // 2])
    with pytest.raises(cache.CacheError, match="train-0000_000000.npz"):
        src[0]
    # without the checksum the archive reader itself must refuse a truncated file
    with pytest.raises(cache.CacheError, match="not a readable frame archive"):
        cache.frame_from_bytes(data[: len(data) // 2], frame_file)
    frame_file.write_bytes(data)
    src[0]
    png = d / json.loads((d / "done" / "train-0000_000000.json").read_text())["superpixels"]["sam"]["maps"][0]
    raw = bytearray(png.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    png.write_bytes(bytes(raw))
    with pytest.raises(cache.CacheError, match=png.name):
        src.superpixels(0, "sam")
    with pytest.raises(cache.CacheError, match="no 'nope' superpixels"):
        src.superpixels(0, "nope")


def test_atomic_write_leaves_no_partial_file(tmp_path, monkeypatch):
    target = tmp_path / "x.bin"
    import os

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        cache.atomic_write_bytes(target, b"123")
    assert not target.exists() and list(tmp_path.iterdir()) == []


def test_feature_norm_selects_named_columns_and_refuses_unknown_ones():
    from largead_jax.prepared.feature_stats import FeatureNorm

    stats = {"names": ["intensity", "ring"], "mean": [10.0, 2.0], "std": [5.0, 4.0]}
    feats = np.array([[20.0, 6.0], [0.0, 2.0]], np.float32)
    out = FeatureNorm.from_stats(stats, ("ring", "intensity"))(feats)
    np.testing.assert_array_equal(out, [[1.0, 2.0], [0.0, -2.0]])  # (6-2)/4, (20-10)/5; (2-2)/4, (0-10)/5
    assert out.dtype == np.float32
    with pytest.raises(ValueError, match="srcA.*'elongation'"):
        FeatureNorm.from_stats(stats, ("intensity", "elongation"), "srcA")


def test_prepared_images_and_superpixels_at_the_working_resolution(tmp_path):
    from largead_jax.data.projection import project_points
    from largead_jax.superpixels.kinds import working_hw

    config = _config(1)
    config.data.image_max_pixels = 60_000           # the 620 x 188 camera (116,560 pixels) is shrunk
    root = prepare(config, tmp_path, progress=False)
    src = cache.PreparedSource(root, "train", "synthetic:kitti_like")
    raw = load_source("synthetic:kitti_like", split="train", num_scenes=1, frames_per_scene=1)[0]
    got, rc = src[0], raw.cameras[0]
    hw = working_hw(rc.hw, 60_000)
    assert hw == (135, 445) and got.cameras[0].hw == hw
    np.testing.assert_array_equal(got.points, raw.points)
    for kind in ("slic", "sam", "seem"):
        assert src.superpixels(0, kind)[0][0].shape == hw
    # the rescaled intrinsics put each point where the shrunk image shows it: u' = (u + 0.5) s - 0.5
    i0, _, uv0, _ = project_points(raw.points, rc.K, rc.T_cam_lidar, rc.hw)
    i1, _, uv1, _ = project_points(got.points, got.cameras[0].K, got.cameras[0].T_cam_lidar, hw)
    both, a, b = np.intersect1d(i0, i1, return_indices=True)
    s = np.array([hw[1] / rc.hw[1], hw[0] / rc.hw[0]])
    np.testing.assert_allclose(uv1[b], (uv0[a] + 0.5) * s - 0.5, atol=1e-9)
    assert len(both) > 0.95 * len(i0)
    # the image itself: the raw one averaged down (INTER_AREA), not cropped
    assert abs(float(got.cameras[0].image.mean()) - float(rc.image.mean())) < 2.0


def test_prepare_workers_0_means_every_core_the_process_may_use():
    import subprocess
    import sys

    # a job-array slot pinned to one core gets one worker, not os.cpu_count()
    code = ("import os; os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]}); "
            "from largead_jax.prepared.pool import usable_cores; print(usable_cores())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "1"
    assert base_config().data.prepare_workers == 0
