"""Readers of nuScenes, the SemanticKITTI family and Waymo v2: fixtures written in the real
formats read back as the frames they came from; bad input fails with the file and the problem."""
import dataclasses
import json
import re

import numpy as np
import pytest

from formats import TO_KITTI_RAW, TO_NUSC_RAW, TO_WAYMO, waymo_grid, write_kitti, write_nuscenes, write_waymo
from largead_jax.data.projection import project_points
from largead_jax.data.readers import kitti_format, nuscenes
from largead_jax.data.readers.common import ReaderError, matrix_quaternion, quaternion_matrix
from largead_jax.data.sources import class_info, load_source
from largead_jax.data.synthetic.profiles import get_profile


@pytest.fixture(scope="module")
def synth():
    def frames(profile, n=2, cameras=True):
        src = load_source(f"synthetic:{profile}", num_scenes=1, frames_per_scene=n, seed=5, cameras=cameras)
        return [src[i] for i in range(n)]
    return {"nuscenes_like": frames("nuscenes_like"), "kitti_like": frames("kitti_like"),
            "waymo_like": frames("waymo_like")}


def _same_pairs(a, b, hw):
    """The point -> pixel matches of two cameras over the same points agree (same points, the
    same sub-pixel position; a rounded pixel may differ only where uv sits on a .5 boundary)."""
    ia, pa, uva, _ = project_points(a[0], a[1], a[2], hw)
    ib, pb, uvb, _ = project_points(b[0], b[1], b[2], hw)
    np.testing.assert_array_equal(ia, ib)
    np.testing.assert_allclose(uva, uvb, atol=1e-6)
    tie = (np.abs(np.abs(uva - np.floor(uva)) - 0.5) < 1e-6)[:, ::-1]     # (u, v) -> (row, col)
    assert ((pa == pb) | tie).all()


def test_quaternions_by_hand():
    c = np.sqrt(0.5)
    np.testing.assert_allclose(quaternion_matrix([c, 0, 0, c]), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    R = quaternion_matrix(nuscenes_q := [0.70780, -0.00649, 0.01065, -0.70631])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(matrix_quaternion(R), np.asarray(nuscenes_q) / np.linalg.norm(nuscenes_q), atol=1e-12)


# ------------------------------------------------------------------------------- nuScenes
@pytest.fixture(scope="module")
def nusc_root(tmp_path_factory, synth):
    root = tmp_path_factory.mktemp("nuscenes")
    write_nuscenes(root, {"scene-0001": synth["nuscenes_like"], "scene-0002": synth["nuscenes_like"][:1]})
    (root / "splits.json").write_text(json.dumps({"train": ["scene-0001"], "val": ["scene-0002"]}))
    return root


def test_nuscenes_reads_back_the_frame(nusc_root, synth):
    src = load_source("nuscenes", nusc_root, "train", split_file=str(nusc_root / "splits.json"))
    assert len(src) == 2 and len(load_source("nuscenes", nusc_root, "val", split_file=str(nusc_root / "splits.json"))) == 1
    for k, want in enumerate(synth["nuscenes_like"]):
        got = src[k]
        assert (got.sequence, got.index, got.source) == ("scene-0001", k, "nuscenes") and src.item_name(k) == f"scene-0001_{k:06d}"
        np.testing.assert_array_equal(got.points, want.points)
        np.testing.assert_array_equal(got.features, want.features[:, :2])
        np.testing.assert_array_equal(got.labels, nuscenes.LUT[np.vectorize(TO_NUSC_RAW.get)(want.labels)])
        np.testing.assert_allclose(got.pose, want.pose, atol=1e-9)
        assert [c.name for c in got.cameras] == list(nuscenes.CAMERAS)
        for gc, wc in zip(got.cameras, want.cameras):
            assert np.abs(gc.image.astype(int) - wc.image).mean() < 3.0      # JPEG at quality 100, 4:2:0 chroma
            np.testing.assert_allclose(gc.T_cam_lidar, wc.T_cam_lidar, atol=1e-9)
            _same_pairs((got.points, gc.K, gc.T_cam_lidar), (want.points, wc.K, wc.T_cam_lidar), wc.hw)
    names, vehicles = class_info("nuscenes")
    assert len(names) == 17 and names[4] == "car" and 4 in vehicles


def test_nuscenes_boxes_come_back_in_the_lidar_frame(nusc_root, synth, tmp_path):
    split = str(nusc_root / "splits.json")
    src = load_source("nuscenes", nusc_root, "train", split_file=split, cameras=False, boxes=True)
    want = synth["nuscenes_like"]
    glob = [{int(i): f.pose[:3, :3] @ c + f.pose[:3, 3] for i, c in zip(f.boxes.instance, f.boxes.center)} for f in want]
    for k, w in enumerate(want):
        got = src[k].boxes
        assert len(got) == len(w.boxes) > 0
        np.testing.assert_allclose(got.center, w.boxes.center, atol=1e-6)
        np.testing.assert_allclose(got.size, w.boxes.size, atol=1e-9)
        np.testing.assert_allclose(np.cos(got.yaw - w.boxes.yaw), 1.0, atol=1e-9)
        np.testing.assert_array_equal(got.cls, nuscenes.LUT[np.vectorize(TO_NUSC_RAW.get)(w.boxes.cls)])
        assert set(got.cls.tolist()) <= set(nuscenes.THING_CLASSES)
        # attribute_tokens -> attribute.json names (the embedded boxes' simulated ones, all set)
        np.testing.assert_array_equal(got.attribute, w.boxes.attribute)
        assert (w.boxes.attribute != "").all() and len(set(w.boxes.attribute.tolist())) >= 2
        for b, inst in enumerate(w.boxes.instance):
            # two key frames 0.5 s apart: the devkit's velocity is the global displacement / 0.5 s,
            # in the LiDAR axes; an instance seen once has none
            if int(inst) in glob[0] and int(inst) in glob[1]:
                v = np.linalg.inv(w.pose[:3, :3]) @ ((glob[1][int(inst)] - glob[0][int(inst)]) / 0.5)
                np.testing.assert_allclose(got.velocity[b], v[:2], atol=1e-6)
            else:
                assert np.isnan(got.velocity[b]).all()
    root = tmp_path / "n"
    import shutil

    shutil.copytree(nusc_root, root)
    tdir = root / "v1.0-mini"
    ann = json.loads((tdir / "sample_annotation.json").read_text())
    first = [a for a in ann if a["sample_token"] == ann[0]["sample_token"]]
    ann[0]["num_lidar_pts"] = 0                                             # no LiDAR points: dropped
    cats = json.loads((tdir / "category.json").read_text())
    inst = json.loads((tdir / "instance.json").read_text())
    noise = next(c["token"] for c in cats if c["name"] == "animal")
    other = next(i for i in inst if i["token"] == first[1]["instance_token"])
    other["category_token"] = noise                                         # no detection class: dropped
    (tdir / "instance.json").write_text(json.dumps(inst))
    (tdir / "sample_annotation.json").write_text(json.dumps(ann))
    src = load_source("nuscenes", root, "train", split_file=split, cameras=False, boxes=True)
    assert len(src[0].boxes) == len(want[0].boxes) - 2
    next(a for a in ann if a["prev"])["size"] = [1.0, -2.0, 1.5]            # frame 1 of scene-0001
    (tdir / "sample_annotation.json").write_text(json.dumps(ann))
    src = load_source("nuscenes", root, "train", split_file=split, cameras=False, boxes=True)
    with pytest.raises(ReaderError, match=r"sample_annotation.json: annotation .* has size \[1.0, -2.0, 1.5\]"):
        src[1]
    # the devkit refuses an annotation with two attributes; so does the reader
    ann = json.loads((tdir / "sample_annotation.json").read_text())
    next(a for a in ann if a["prev"])["size"] = [1.0, 2.0, 1.5]
    kept = next(a for a in ann[1:] if a["sample_token"] == ann[0]["sample_token"] and a["instance_token"] != other["token"])
    kept["attribute_tokens"] = kept["attribute_tokens"] * 2
    (tdir / "sample_annotation.json").write_text(json.dumps(ann))
    src = load_source("nuscenes", root, "train", split_file=split, cameras=False, boxes=True)
    with pytest.raises(ReaderError, match=r"annotation .* has attribute_tokens .* \(at most one\)"):
        src[0]


def test_nuscenes_bad_inputs(nusc_root, tmp_path):
    import shutil

    root = tmp_path / "n"
    shutil.copytree(nusc_root, root)
    split = str(root / "splits.json")
    src = load_source("nuscenes", root, "train", split_file=split)
    sd = json.loads((root / "v1.0-mini" / "sample_data.json").read_text())
    lidar = next(r for r in sd if r["filename"].endswith(".pcd.bin"))
    bin_path = root / lidar["filename"]
    data = bin_path.read_bytes()
    bin_path.write_bytes(data[:-7])                                          # truncated scan
    with pytest.raises(ReaderError, match="truncated") as e:
        src[0]
    assert str(bin_path) in str(e.value)
    pts = np.frombuffer(data, "<f4").copy().reshape(-1, 5)
    pts[3, 1] = np.nan
    pts.astype("<f4").tofile(bin_path)                                       # NaN point
    with pytest.raises(ReaderError, match="NaN"):
        src[0]
    bin_path.write_bytes(data)
    seg = root / f"lidarseg/v1.0-mini/{lidar['token']}_lidarseg.bin"
    lab = seg.read_bytes()
    seg.write_bytes(lab[:-3])                                                # label count disagrees
    with pytest.raises(ReaderError, match="labels for a scan"):
        src[0]
    seg.write_bytes(lab)
    cam = next(r for r in sd if r["filename"].endswith(".jpg") and r["sample_token"] == lidar["sample_token"])
    img = root / cam["filename"]
    img.write_bytes(b"not a jpeg")                                           # undecodable image
    with pytest.raises(ReaderError, match="undecodable") as e:
        src[0]
    assert str(img) in str(e.value)
    cs = json.loads((root / "v1.0-mini" / "calibrated_sensor.json").read_text())
    (root / "v1.0-mini" / "calibrated_sensor.json").write_text(
        json.dumps([r for r in cs if r["token"] != cam["calibrated_sensor_token"]]))   # missing calibration record
    with pytest.raises(ReaderError, match="calibrated_sensor"):
        load_source("nuscenes", root, "train", split_file=split)
    (root / "v1.0-mini" / "ego_pose.json").unlink()                          # missing table
    with pytest.raises(ReaderError, match="ego_pose.json: missing"):
        load_source("nuscenes", root, "train", split_file=split)
    with pytest.raises(ReaderError, match="split_file"):
        load_source("nuscenes", root, "train", version="v1.0-trainval")


# ------------------------------------------------------------------------------- KITTI family
@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory, synth):
    root = tmp_path_factory.mktemp("kitti")
    write_kitti(root, "00", synth["kitti_like"])
    write_kitti(root, "08", synth["kitti_like"][:1])
    return root


def test_semantickitti_reads_back_the_frame(kitti_root, synth):
    src = load_source("semantickitti", kitti_root, "train", sequences=[0])
    assert len(src) == 2 and len(load_source("semantickitti", kitti_root, "val")) == 1    # val = sequence 08
    for k, want in enumerate(synth["kitti_like"]):
        got = src[k]
        np.testing.assert_array_equal(got.points, want.points)
        np.testing.assert_array_equal(got.features, want.features)
        lm = kitti_format.lookup_table(kitti_format.LEARNING_MAP)
        np.testing.assert_array_equal(got.labels, lm[np.vectorize(TO_KITTI_RAW.get)(want.labels)])
        np.testing.assert_array_equal(got.instances, want.instances)
        np.testing.assert_allclose(got.pose, want.pose, atol=1e-6)
        (gc,), (wc,) = got.cameras, want.cameras
        np.testing.assert_array_equal(gc.image, wc.image)                     # PNG: lossless
        np.testing.assert_allclose(gc.K, wc.K, rtol=1e-9)
        np.testing.assert_allclose(gc.T_cam_lidar, wc.T_cam_lidar, atol=1e-9)
        _same_pairs((got.points, gc.K, gc.T_cam_lidar), (want.points, wc.K, wc.T_cam_lidar), wc.hw)


def test_kitti_family_label_map_file(kitti_root, tmp_path):
    """Another dataset of the family: its own yaml (semantic-kitti-api layout) maps the classes."""
    (tmp_path / "poss.yaml").write_text(
        "labels:\n  0: unlabeled\n  40: road\n  10: car\n"
        "learning_map:\n  0: 0\n  40: 1\n  10: 2\n  48: 1\n  72: 0\n  50: 0\n  70: 0\n  80: 0\n  81: 0\n  18: 2\n"
        "  30: 0\n  31: 0\n"
        "learning_map_inv:\n  0: 0\n  1: 40\n  2: 10\n"
        "split:\n  train: [0]\n  valid: [8]\n")
    src = load_source("semanticposs", kitti_root, "val", label_map=str(tmp_path / "poss.yaml"))
    f = src[0]
    assert set(np.unique(f.labels)) <= {0, 1, 2} and (f.labels == 2).any()
    names, vehicles = class_info("semanticposs", {"label_map": str(tmp_path / "poss.yaml")})
    assert names == ("unlabeled", "road", "car") and vehicles == (2,)


@pytest.mark.parametrize("entry, what", [("-1: 3", "-1: 3 is outside 0..65535"), ("4000000000: 1", "outside 0..65535"),
                                         ("10: -2", "10: -2 is outside"), ("x: 1", "'x': 1 is not integer"),
                                         ("10: 1.5", "10: 1.5 is outside")])
def test_label_map_keys_and_classes_are_16_bit_and_non_negative(tmp_path, entry, what):
    """A key -1 remapped raw id 65535 (the table's last row); a key of 4e9 allocated 16 GiB."""
    from largead_jax.data.readers.kitti_format import load_label_map

    (tmp_path / "m.yaml").write_text(f"learning_map:\n  0: 0\n  {entry}\n")
    with pytest.raises(ReaderError, match=r"m\.yaml: 'learning_map' entry .*" + re.escape(what)):
        load_label_map(tmp_path / "m.yaml")


def test_kitti_bad_inputs(kitti_root, tmp_path):
    import shutil

    root = tmp_path / "k"
    shutil.copytree(kitti_root, root)
    d = root / "sequences" / "00"
    scan = d / "velodyne" / "000000.bin"
    data = scan.read_bytes()
    scan.write_bytes(data[:-2])
    with pytest.raises(ReaderError, match="truncated") as e:
        load_source("semantickitti", root, "train", sequences=[0])[0]
    assert str(scan) in str(e.value)
    scan.write_bytes(data)
    lab = d / "labels" / "000000.label"
    lab.write_bytes(lab.read_bytes()[:-8])
    with pytest.raises(ReaderError, match="labels for a scan"):
        load_source("semantickitti", root, "train", sequences=[0])[0]
    shutil.copy(kitti_root / "sequences" / "00" / "labels" / "000000.label", lab)
    calib = (d / "calib.txt").read_text()
    (d / "calib.txt").write_text("\n".join(ln for ln in calib.splitlines() if not ln.startswith("Tr")))
    with pytest.raises(ReaderError, match="Tr"):
        load_source("semantickitti", root, "train", sequences=[0])[0]
    (d / "calib.txt").write_text(calib)
    (d / "image_2" / "000001.png").write_bytes(b"\x89PNG broken")
    with pytest.raises(ReaderError, match="undecodable"):
        load_source("semantickitti", root, "train", sequences=[0])[1]
    (d / "poses.txt").unlink()
    with pytest.raises(ReaderError, match="poses.txt: missing"):
        load_source("semantickitti", root, "train", sequences=[0])[0]


# ------------------------------------------------------------------------------- Waymo v2
@pytest.fixture(scope="module")
def waymo_root(tmp_path_factory, synth):
    pytest.importorskip("pyarrow")
    root = tmp_path_factory.mktemp("waymo")
    write_waymo(root, "training", "segment-1", synth["waymo_like"], get_profile("waymo_like"))
    return root


def test_waymo_reads_back_the_frame(waymo_root, synth):
    from largead_jax.data.readers import waymo

    src = load_source("waymo", waymo_root, "train")
    assert len(src) == 2
    _, E = waymo_grid(get_profile("waymo_like"))
    for k, want in enumerate(synth["waymo_like"]):
        got = src[k]
        from sklearn.neighbors import NearestNeighbors

        vehicle = want.points.astype(np.float64) @ E[:3, :3].T + E[:3, 3]
        assert len(got.points) == len(want.points)
        dist, nn = NearestNeighbors(n_neighbors=1).fit(vehicle).kneighbors(got.points)
        match = nn[:, 0]                                   # the range image reorders points
        assert dist.max() < 2e-4 and len(np.unique(match)) == len(match)
        np.testing.assert_allclose(got.features, want.features[match], atol=1e-5)
        np.testing.assert_array_equal(got.labels, np.vectorize(TO_WAYMO.get)(want.labels)[match])
        np.testing.assert_allclose(got.pose @ E, want.pose, atol=1e-9)       # world <- vehicle <- sensor
        assert [c.name for c in got.cameras] == list(waymo.CAMERA_NAMES.values())
        for gc, wc in zip(got.cameras, want.cameras):
            assert np.abs(gc.image.astype(int) - wc.image).mean() < 3.0
            np.testing.assert_allclose(gc.T_cam_lidar, wc.T_cam_lidar @ np.linalg.inv(E), atol=1e-9)
            gi, _, guv, _ = project_points(got.points, gc.K, gc.T_cam_lidar, wc.hw)
            wi, _, wuv, _ = project_points(want.points[match], wc.K, wc.T_cam_lidar, wc.hw)
            np.testing.assert_array_equal(gi, wi)
            np.testing.assert_allclose(guv, wuv, atol=0.05)      # float32 points: sub-pixel agreement
    assert class_info("waymo")[0][18] == "road"


def test_waymo_range_image_formula_by_hand():
    """One return per column of a 2 x 4 range image against the toolkit's formula written out."""
    from largead_jax.data.readers.waymo import range_image_to_points

    E = np.eye(4)
    E[:3, 3] = [1.0, 0.0, 2.0]
    ri = np.zeros((2, 4, 4))
    ri[0, :, 0] = 10.0
    inc = np.radians([5.0, -5.0])                 # row 0 is the top beam
    pts, keep = range_image_to_points(ri, E, inc)
    assert keep.sum() == 4
    for j in range(4):
        az = (2 * ((4 - j - 0.5) / 4) - 1) * np.pi
        want = [10 * np.cos(az) * np.cos(inc[0]) + 1, 10 * np.sin(az) * np.cos(inc[0]), 10 * np.sin(inc[0]) + 2]
        np.testing.assert_allclose(pts[j], want, atol=1e-12)


def test_waymo_bad_inputs(waymo_root, tmp_path):
    import shutil

    import pyarrow.parquet as pq

    root = tmp_path / "w"
    shutil.copytree(waymo_root, root)
    cal = root / "training" / "lidar_calibration" / "segment-1.parquet"
    t = pq.read_table(cal)
    pq.write_table(t.drop_columns(["[LiDARCalibrationComponent].extrinsic.transform"]), cal)
    with pytest.raises(ReaderError, match="missing column") as e:
        load_source("waymo", root, "train")[0]
    assert str(cal) in str(e.value)
    pq.write_table(t, cal)
    img = root / "training" / "camera_image" / "segment-1.parquet"
    ti = pq.read_table(img).to_pylist()
    ti[0]["[CameraImageComponent].image"] = b"broken"
    import pyarrow as pa

    pq.write_table(pa.Table.from_pylist(ti), img)
    with pytest.raises(ReaderError, match="undecodable"):
        load_source("waymo", root, "train")[0]
    (root / "training" / "vehicle_pose" / "segment-1.parquet").unlink()
    with pytest.raises(ReaderError, match="vehicle_pose.*missing parquet"):
        load_source("waymo", root, "train", cameras=False)[0]


def _kitti_config(root, on_error):
    import ml_collections as mlc

    from largead_jax.defaults import base_config, dataset_source

    c = base_config()
    c.data.sources = mlc.ConfigDict(dict(kitti=dataset_source("semantickitti", root, on_error=on_error, sequences=[0])))
    c.data.superpixel_kinds = ("slic",)
    c.data.temporal.enabled = False
    c.data.prepare_workers = 1
    return c


def test_prepare_skips_bad_frames_only_when_asked(kitti_root, tmp_path, caplog):
    import logging
    import shutil

    from largead_jax.prepared.cache import CacheError, PreparedSource
    from largead_jax.prepared.prepare import is_prepared, prepare

    root = tmp_path / "k"
    shutil.copytree(kitti_root, root)
    bad = root / "sequences" / "00" / "velodyne" / "000001.bin"
    bad.write_bytes(bad.read_bytes()[:-3])
    with pytest.raises(ReaderError, match="truncated"):
        prepare(_kitti_config(root, "raise"), tmp_path / "w1", splits=("train",), progress=False)
    c = _kitti_config(root, "skip")
    with caplog.at_level(logging.WARNING):
        data = prepare(c, tmp_path / "w2", splits=("train",), progress=False)
    assert "1 bad frames skipped" in caplog.text and str(bad) in caplog.text
    out = data / "semantickitti" / "train"
    skipped = json.loads((out / "skipped.json").read_text())
    assert [r["skipped"] for r in skipped] == [1] and "truncated" in skipped[0]["error"]
    assert is_prepared(c, tmp_path / "w2", splits=("train",))
    src = PreparedSource(data, "train", "semantickitti")
    assert len(src) == 1 and src.items == ["00_000000"]
    png = out / "superpixels" / "slic" / "00_000000_image_2.png"
    png.unlink()                                                  # a missing superpixel file
    with pytest.raises(CacheError, match="missing") as e:
        src.superpixels(0, "slic")
    assert str(png) in str(e.value)


def test_imported_vfm_masks_are_prepared_for_a_real_dataset(kitti_root, tmp_path):
    """SAM masks (RLE JSON) and a SEEM panoptic map written offline become the prepared
    superpixels of a KITTI-format dataset; a missing mask file names itself."""
    import cv2

    from largead_jax.prepared.cache import PreparedSource
    from largead_jax.prepared.prepare import prepare
    from largead_jax.superpixels.kinds import resize_ids, working_hw
    from largead_jax.superpixels.vfm_files import VFMFileError
    from largead_jax.superpixels.vfm_import import encode_rle, sam_masks_to_ids

    H, W = 188, 620
    vfm = tmp_path / "vfm"
    (vfm / "sam").mkdir(parents=True)
    (vfm / "seem").mkdir()
    yy, xx = np.mgrid[:H, :W]
    wanted = {}
    for k in range(2):
        masks = [{"segmentation": encode_rle(xx < 300 + 10 * k), "area": int((xx < 300 + 10 * k).sum())},
                 {"segmentation": encode_rle((yy > 100) & (xx > 50)), "area": int(((yy > 100) & (xx > 50)).sum())}]
        (vfm / "sam" / f"00_{k:06d}_image_2.json").write_text(json.dumps(masks))
        wanted[k] = sam_masks_to_ids(masks, (H, W))
        pan = np.where(yy < 90, 7, 12).astype(np.uint16)
        cv2.imwrite(str(vfm / "seem" / f"00_{k:06d}_image_2.png"), pan)
        (vfm / "seem" / f"00_{k:06d}_image_2.json").write_text(
            json.dumps([{"id": 7, "category_id": 3}, {"id": 12, "category_id": 5}]))
    c = _kitti_config(kitti_root, "raise")
    c.data.sources.kitti.vfm_dir = str(vfm)
    c.data.superpixel_kinds = ("sam", "seem")
    data = prepare(c, tmp_path / "w", splits=("train",), progress=False)
    src = PreparedSource(data, "train", "semantickitti")
    hw = working_hw((H, W), c.data.image_max_pixels)   # stored at the working resolution, by nearest neighbour
    assert hw == (167, 551)
    for k in range(2):
        (sam,), _ = src.superpixels(k, "sam")
        np.testing.assert_array_equal(sam, resize_ids(wanted[k], hw))
        (seem,), (cls,) = src.superpixels(k, "seem")
        np.testing.assert_array_equal(seem, resize_ids(np.where(yy < 90, 0, 1), hw))
        np.testing.assert_array_equal(cls, [3, 5])
    (vfm / "sam" / "00_000001_image_2.json").unlink()
    with pytest.raises(VFMFileError, match="00_000001_image_2.json: missing SAM masks"):
        prepare(c, tmp_path / "w2", splits=("train",), progress=False)
    c.data.sources.kitti.vfm_dir = ""
    with pytest.raises(ValueError, match="vfm_dir"):
        prepare(c, tmp_path / "w3", splits=("train",), progress=False)


# ------------------------------------------------------------ errors before work (prepare's preflight)
def test_an_empty_split_is_named_before_any_frame_is_prepared(nusc_root, tmp_path):
    import ml_collections as mlc

    from largead_jax.defaults import base_config, dataset_source
    from largead_jax.prepared.prepare import prepare
    from largead_jax.prepared.source_check import SourceError

    (tmp_path / "splits.json").write_text(json.dumps({"train": ["scene-0001"], "val": []}))  # a mini_train-only copy
    c = base_config()
    c.data.sources = mlc.ConfigDict(dict(n=dataset_source("nuscenes", nusc_root,
                                                          split_file=str(tmp_path / "splits.json"))))
    c.data.superpixel_kinds = ("slic",)
    with pytest.raises(SourceError, match=r"data\.sources\.n \(nuscenes at .*\): split 'val' has no frames; "
                                          r".*options\.split_file"):
        prepare(c, tmp_path / "w", progress=False)
    assert not list((tmp_path / "w").rglob("*.npz"))     # train was not prepared first
    c.data.sources.n.options.version = "v1.0-trainval"   # a version folder the copy does not have
    with pytest.raises(SourceError, match=r"data\.sources\.n .*split 'train': .*v1\.0-trainval"):
        prepare(c, tmp_path / "w2", progress=False)


def test_a_missing_root_or_image_folder_is_named_before_any_work(kitti_root, nusc_root, tmp_path):
    import shutil

    import ml_collections as mlc

    from largead_jax.defaults import dataset_source
    from largead_jax.prepared.prepare import prepare
    from largead_jax.prepared.source_check import SourceError

    with pytest.raises(SourceError, match=r"data\.sources\.kitti .*split 'train': .*nowhere.*missing scan folder"):
        prepare(_kitti_config(tmp_path / "nowhere", "raise"), tmp_path / "w0", progress=False)
    root = tmp_path / "n"
    shutil.copytree(nusc_root, root)
    shutil.rmtree(root / "samples" / "CAM_BACK")   # a camera folder lost in the copy
    c = _kitti_config(kitti_root, "raise")
    for on_error in ("raise", "skip"):   # skip: none of the first SKIP_PROBE frames reads, so the source is wrong
        c.data.sources = mlc.ConfigDict(dict(n=dataset_source("nuscenes", root, on_error=on_error,
                                                              split_file=str(root / "splits.json"))))
        with pytest.raises(SourceError, match=r"split 'train': the first frames? cannot be read .*CAM_BACK"):
            prepare(c, tmp_path / f"w_{on_error}", progress=False)
        assert not list((tmp_path / f"w_{on_error}").rglob("*.npz"))


def test_vfm_kinds_without_their_mask_folder_fail_at_validation(kitti_root, tmp_path):
    from largead_jax.config_check import problems
    from largead_jax.prepared.prepare import prepare
    from largead_jax.prepared.source_check import SourceError

    c = _kitti_config(kitti_root, "raise")
    c.data.superpixel_kinds = ("slic", "sam", "seem")
    assert any(re.match(r"data\.sources\.kitti\.vfm_dir: .*\['sam', 'seem'\].*set vfm_dir", p) for p in problems(c))
    c.data.sources.kitti.vfm_dir = str(tmp_path / "no_masks")
    assert not any("vfm_dir" in p for p in problems(c))
    with pytest.raises(SourceError, match=r"vfm_dir .*no_masks' is not a folder"):
        prepare(c, tmp_path / "w", progress=False)


# ------------------------------------------------------------------- Robo3D's corrupted sets
def _kitti_c(root, frames):
    """A SemanticKITTI-C tree: every corruption and level holds the frames' scans (raw
    SemanticKITTI ids, instance 7), each set missing its own number of first points."""
    from largead_jax.downstream.corruptions import CORRUPTIONS, LEVELS

    drop = {}
    for ci, c in enumerate(CORRUPTIONS):
        for li, lv in enumerate(LEVELS):
            d = root / c / lv
            (d / "velodyne").mkdir(parents=True)
            (d / "labels").mkdir()
            n = drop[c, lv] = 10 * ci + li
            for k, f in enumerate(frames):
                np.c_[f.points, f.features[:, :1]][n:].astype("<f4").tofile(d / "velodyne" / f"{k:06d}.bin")
                raw = np.vectorize(TO_KITTI_RAW.get)(f.labels[n:]).astype(np.uint32) | (7 << 16)
                raw.astype("<u4").tofile(d / "labels" / f"{k:06d}.label")
    return drop


def test_robo3d_semantickitti_c_is_read_as_written_and_scored_set_by_set(synth, tmp_path):
    import shutil

    import ml_collections as mlc

    from largead_jax.data.readers.robo3d import corrupted_set
    from largead_jax.defaults import base_config, dataset_source
    from largead_jax.downstream.corruptions import CORRUPTIONS
    from largead_jax.downstream.robustness import corrupted_scores, robo3d_sets
    from largead_jax.downstream.spec import DownstreamSpec

    frames = synth["kitti_like"]
    drop = _kitti_c(tmp_path / "SemanticKITTI-C", frames)
    lm = kitti_format.lookup_table(kitti_format.LEARNING_MAP)
    src = mlc.ConfigDict(dict(name="semantickitti", root=str(tmp_path), options={}))
    got, want, n = corrupted_set(tmp_path / "SemanticKITTI-C", "snow", "heavy", src)[1], frames[1], drop["snow", "heavy"]
    np.testing.assert_array_equal(got.points, want.points[n:])
    np.testing.assert_array_equal(got.features, want.features[n:, :1])
    np.testing.assert_array_equal(got.labels, lm[np.vectorize(TO_KITTI_RAW.get)(want.labels[n:])])
    # the job's view: all 24 sets opened first, each scored on its own scans
    c = base_config()
    c.data.sources = mlc.ConfigDict(dict(k=dataset_source("semantickitti", str(tmp_path), sequences=[8])))
    c.robustness.corrupted_root = str(tmp_path / "SemanticKITTI-C")
    spec = DownstreamSpec.of(c, tmp_path)   # the job's view of the probed source (nothing prepared is read)
    sets = robo3d_sets(c.robustness.corrupted_root, spec, 10)
    assert set(sets) == {(cr, lv) for cr in CORRUPTIONS for lv in range(3)}
    truth = {p.tobytes(): int(lm[TO_KITTI_RAW[int(y)]]) for f in frames for p, y in zip(f.points, f.labels)}

    class Oracle:   # each point's true class, looked up by its coordinates: 100% wherever the pairing is right
        stats = {"names": ["intensity"], "mean": [0.0], "std": [1.0]}

        def predict(self, pts, feats):
            return np.array([truth[p.tobytes()] for p in pts])

    clean = [dataclasses.replace(f, labels=lm[np.vectorize(TO_KITTI_RAW.get)(f.labels)]) for f in frames]
    r = corrupted_scores(Oracle(), clean, ("intensity",), kitti_format.CLASS_NAMES, None, 0, False, "o", sets)
    assert set(r) == {"clean", *CORRUPTIONS} and r["clean"] == pytest.approx(100.0)
    assert all(r[cr] == pytest.approx([100.0] * 3) for cr in CORRUPTIONS)
    # a set without one of its folders is named before any work
    shutil.rmtree(tmp_path / "SemanticKITTI-C" / "fog" / "moderate")
    with pytest.raises(ReaderError, match=r"fog/moderate: missing \(a Robo3D set holds <corruption>/<level>/"):
        robo3d_sets(c.robustness.corrupted_root, spec, 10)


def test_robo3d_nuscenes_c_reads_the_corrupted_files_through_the_sources_tables(nusc_root, tmp_path):
    import shutil

    import ml_collections as mlc

    from largead_jax.data.readers.robo3d import corrupted_set

    clean = load_source("nuscenes", nusc_root, "val", split_file=str(nusc_root / "splits.json"), cameras=False)
    lid = clean.keyframes[(clean.items[0][2], "LIDAR_TOP")]
    seg = clean.seg[lid["token"]]
    d = tmp_path / "nuScenes-C" / "beam_missing" / "light"
    raw = np.fromfile(nusc_root / lid["filename"], np.float32).reshape(-1, 5)
    lab = np.fromfile(nusc_root / seg, np.uint8)
    keep = np.arange(len(raw)) % 3 != 0                                     # a third of the points gone
    for rel, data in ((lid["filename"], raw[keep]), (seg, lab[keep])):
        (d / rel).parent.mkdir(parents=True, exist_ok=True)
        data.tofile(d / rel)
    src = mlc.ConfigDict(dict(name="nuscenes", root=str(nusc_root), options={"split_file": str(nusc_root / "splits.json")}))
    got = corrupted_set(tmp_path / "nuScenes-C", "beam_missing", "light", src)[0]
    want = clean[0]
    np.testing.assert_array_equal(got.points, want.points[keep])
    np.testing.assert_array_equal(got.labels, want.labels[keep])
    np.testing.assert_array_equal(got.features, want.features[keep])
    shutil.rmtree(d / "lidarseg")
    with pytest.raises(ReaderError, match="lidarseg"):
        corrupted_set(tmp_path / "nuScenes-C", "beam_missing", "light", src)[0]


def _devkit_multisweep(root, tables, key_sd, nsweeps, min_distance=1.0):
    """nuscenes-devkit's LidarPointCloud.from_file_multisweep, re-derived here from its
    documented steps with plain numpy (the devkit pins numpy < 2 and cannot share this
    environment): each sweep loses its points within min_distance in x and y of its sensor,
    then goes sensor -> ego -> global -> reference ego -> reference sensor; times are the
    reference time minus the sweep's."""
    from largead_jax.data.readers.common import transform

    sd_by, cs_by, ep_by = ({r["token"]: r for r in tables[t]} for t in ("sample_data", "calibrated_sensor", "ego_pose"))
    mat = lambda r: transform(r["translation"], r["rotation"])  # noqa: E731
    ref_from_global = np.linalg.inv(mat(ep_by[key_sd["ego_pose_token"]]) @ mat(cs_by[key_sd["calibrated_sensor_token"]]))
    pts, times, cur = [], [], key_sd
    for _ in range(nsweeps):
        p = np.fromfile(root / cur["filename"], np.float32).reshape(-1, 5).T
        p = p[:, ~((np.abs(p[0]) < min_distance) & (np.abs(p[1]) < min_distance))]
        T = ref_from_global @ mat(ep_by[cur["ego_pose_token"]]) @ mat(cs_by[cur["calibrated_sensor_token"]])
        xyz = T[:3, :3] @ p[:3].astype(np.float64) + T[:3, 3:4]
        pts.append(np.r_[xyz, p[3:]])
        times.append(np.full(p.shape[1], 1e-6 * key_sd["timestamp"] - 1e-6 * cur["timestamp"]))
        if cur["prev"] == "":
            break
        cur = sd_by[cur["prev"]]
    return np.concatenate(pts, 1).T, np.concatenate(times)


def test_nuscenes_sweeps_are_the_devkits_multisweep(nusc_root, tmp_path):
    import shutil

    root = tmp_path / "n"
    shutil.copytree(nusc_root, root)
    tdir = root / "v1.0-mini"
    T = {t: json.loads((tdir / f"{t}.json").read_text()) for t in ("sample_data", "ego_pose", "sample")}
    lidar = [r for r in T["sample_data"] if r["filename"].endswith(".pcd.bin")]
    key1 = next(r for r in lidar if r["sample_token"] == T["sample"][1]["token"])    # scene-0001, frame 1
    key0 = next(r for r in lidar if r["sample_token"] == T["sample"][0]["token"])
    # a non-key sweep between the two key frames: frame 0's points, 20 cm further, its own pose and time
    ep0 = next(e for e in T["ego_pose"] if e["token"] == key0["ego_pose_token"])
    ep = dict(ep0, token="ep_sweep", timestamp=key0["timestamp"] + 250_000,
              translation=(np.asarray(ep0["translation"]) + [0.5, 0.2, 0.0]).tolist())
    T["ego_pose"].append(ep)
    raw = np.fromfile(root / key0["filename"], np.float32).reshape(-1, 5).copy()
    raw[:5, :2] = 0.3                                             # within 1 m of the sensor: dropped
    sweep_file = "sweeps/LIDAR_TOP/fixture__LIDAR_TOP__sweep.pcd.bin"
    (root / sweep_file).parent.mkdir(parents=True, exist_ok=True)
    raw.tofile(root / sweep_file)
    sweep = dict(key0, token="sd_sweep", filename=sweep_file, is_key_frame=False, ego_pose_token="ep_sweep",
                 timestamp=key0["timestamp"] + 250_000, prev=key0["token"], next=key1["token"])
    key1["prev"] = "sd_sweep"
    T["sample_data"].append(sweep)
    for t in ("sample_data", "ego_pose"):
        (tdir / f"{t}.json").write_text(json.dumps(T[t]))
    split = str(root / "splits.json")
    tables = {t: json.loads((tdir / f"{t}.json").read_text()) for t in ("sample_data", "calibrated_sensor", "ego_pose")}
    one = load_source("nuscenes", root, "train", split_file=split, cameras=False)[1]
    for n in (3, 10):                                             # the chain ends after three
        f = load_source("nuscenes", root, "train", split_file=split, cameras=False, sweeps=n)[1]
        want, lag = _devkit_multisweep(root, tables, key1, n)
        assert f.feature_names == ("intensity", "ring", "time_lag") and len(f.points) == len(want)
        np.testing.assert_allclose(f.points, want[:, :3], atol=1e-4)
        np.testing.assert_allclose(f.features[:, :2], want[:, 3:5])
        np.testing.assert_allclose(f.features[:, 2], lag, atol=1e-6)
        assert sorted(set(np.round(lag, 3))) == [0.0, 0.25, 0.5]
        # the key frame's labels stay on its points; sweep points are unlabelled
        k = len(one.points) - int(((np.abs(one.points[:, 0]) < 1) & (np.abs(one.points[:, 1]) < 1)).sum())
        assert (f.labels[k:] == 0).all() and (f.labels[:k] > 0).any()
    with pytest.raises(ReaderError, match="sweeps=0"):
        load_source("nuscenes", root, "train", split_file=split, sweeps=0)
