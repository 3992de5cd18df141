"""One real KITTI frame (../shared/real/kitti_demo, from mmdetection3d's demo data; KITTI's
CC BY-NC-SA licence, so the repository keeps no copy) written as a SemanticKITTI-format
sequence: the reader reads it, its points project as the info pickle's lidar2img says, SLIC and
the superpoints cover the projected points, and one pretraining step with the bundled
EfficientNet-Lite0 teacher runs on it with a finite loss. A clone without ../shared skips."""
import codecs
import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

DEMO = Path(__file__).resolve().parents[1].parent / "shared" / "real" / "kitti_demo"
pytestmark = pytest.mark.skipif(not (DEMO / "000008.pkl").exists(),
                                reason=f"the real KITTI frame is not here ({DEMO}: a clone outside the workspace)")


class _PlainUnpickler(pickle.Unpickler):
    """Plain dicts, lists, numbers and numpy scalars only: any other global is refused."""

    ALLOWED = {("numpy.core.multiarray", "scalar"): np._core.multiarray.scalar, ("numpy", "dtype"): np.dtype,
               ("_codecs", "encode"): codecs.encode}

    def find_class(self, module, name):
        if (module, name) not in self.ALLOWED:
            raise pickle.UnpicklingError(f"{DEMO / '000008.pkl'}: refusing the global {module}.{name}")
        return self.ALLOWED[module, name]


def _info() -> dict:
    with open(DEMO / "000008.pkl", "rb") as f:
        return _PlainUnpickler(f).load()["data_list"][0]


def test_the_restricted_unpickler_refuses_code():
    evil = pickle.dumps(print)   # a global outside the list
    with pytest.raises(pickle.UnpicklingError, match="refusing the global builtins.print"):
        _PlainUnpickler(__import__("io").BytesIO(evil)).load()


@pytest.fixture(scope="module")
def kitti_seq(tmp_path_factory):
    """The frame as sequence 00, scan 000000, of a SemanticKITTI-format root: P2 from the text
    row, Tr = lidar2cam of the info (R0_rect Tr_velo_to_cam: odometry's calibration is rectified)."""
    info = _info()
    p2 = np.loadtxt(DEMO / "000008.txt").reshape(4, 4)
    cam2 = info["images"]["CAM2"]
    np.testing.assert_allclose(np.array(cam2["cam2img"]), p2, atol=1e-4)      # the two calibrations agree
    tr = np.array(cam2["lidar2cam"])
    root = tmp_path_factory.mktemp("real_kitti")
    d = root / "sequences" / "00"
    for sub in ("velodyne", "image_2"):
        (d / sub).mkdir(parents=True)
    shutil.copy(DEMO / "000008.bin", d / "velodyne" / "000000.bin")
    shutil.copy(DEMO / "000008.png", d / "image_2" / "000000.png")
    row = lambda m: " ".join(f"{v:.12e}" for v in np.asarray(m)[:3].reshape(-1))  # noqa: E731
    (d / "calib.txt").write_text(f"P2: {row(p2)}\nTr: {row(tr)}\n")
    (d / "poses.txt").write_text(row(np.eye(4)) + "\n")
    return root, info


def test_the_reader_reads_the_real_frame_and_projects_as_the_info_says(kitti_seq):
    from largead_jax.data.projection import project_points
    from largead_jax.data.sources import load_source

    root, info = kitti_seq
    f = load_source("semantickitti", root, "train", sequences=[0])[0]
    raw = np.fromfile(DEMO / "000008.bin", np.float32).reshape(-1, 4)
    assert len(f.points) == len(raw) == 17238
    np.testing.assert_array_equal(f.points, raw[:, :3])
    cam = f.cameras[0]
    assert cam.image.shape == (375, 1242, 3) and cam.image.std() > 10
    idx, _, uv, _ = project_points(f.points, cam.K, cam.T_cam_lidar, cam.hw)
    assert len(idx) >= 0.95 * len(raw)     # the scan is cut to this camera's view
    # the independent expectation: the info's lidar2img (P2 R0_rect Tr_velo_to_cam) on the raw points
    h = np.c_[raw[:, :3].astype(np.float64), np.ones(len(raw))] @ np.array(info["images"]["CAM2"]["lidar2img"]).T
    want = h[:, :2] / h[:, 2:3]
    np.testing.assert_allclose(uv, want[idx], atol=1e-3)
    inside = (h[:, 2] > 1.0) & (want[:, 0] > 0) & (want[:, 0] < 1241) & (want[:, 1] > 0) & (want[:, 1] < 374)
    ok = np.zeros(len(raw), bool)
    ok[idx] = True
    assert (ok != inside).sum() <= 0.001 * len(raw)   # P2's depth offset (2.7 mm) at the edges only


def test_slic_and_superpoints_cover_the_projected_points(kitti_seq):
    from largead_jax.data.projection import project_points
    from largead_jax.data.sources import load_source
    from largead_jax.superpixels.slic import slic_superpixels

    root, _ = kitti_seq
    f = load_source("semantickitti", root, "train", sequences=[0])[0]
    cam = f.cameras[0]
    sp = slic_superpixels(cam.image, n_segments=150, compactness=6.0, sigma=3.0)
    assert sp.shape == (375, 1242) and (sp >= 0).all() and 50 <= sp.max() + 1 <= 300   # measured: 100
    _, pix, _, _ = project_points(f.points, cam.K, cam.T_cam_lidar, cam.hw)
    ids = sp[pix[:, 0], pix[:, 1]]
    assert (ids >= 0).all()                                         # every projected point has a superpoint
    assert len(np.unique(ids)) >= 0.5 * (sp.max() + 1)   # the points reach most superpixels (74 of 100)


def test_one_pretraining_step_with_the_real_teacher_on_the_real_frame(kitti_seq, tmp_path):
    import ml_collections as mlc

    from largead_jax.defaults import base_config, dataset_source
    from largead_jax.main import run

    root, _ = kitti_seq
    c = base_config()
    c.job = "pretrain"
    c.data.sources = mlc.ConfigDict(dict(kitti=dataset_source("semantickitti", str(root), sequences=[0])))
    c.data.superpixel_kinds = ("slic",)
    c.data.temporal.enabled = False
    c.data.prepare_workers = 1
    for t in ("tmp", "p2s", "cdp"):            # one frame: no temporal pair; no VFM classes
        c.loss[t].enabled = False
    c.model.update(arch="minkunet18", width=0.125, buckets=(32768,), in_features=("intensity",))
    c.pretrain.update(steps=1, batch_size=1, superpixel_kind="slic", image_hw=(96, 320), cameras_per_scan=1,
                      log_every=1, checkpoint_every=1, prefetch=1, term_grad_norms=False)
    c.probe.enabled = False
    assert c.teacher.name == "efficientnet_lite0" and c.teacher.weights == "default"   # the ImageNet weights
    run(c, tmp_path)
    rows = [json.loads(ln) for ln in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    last = rows[-1]
    assert last["step"] == 1 and np.isfinite(last["loss"]) and last["loss"] > 0
