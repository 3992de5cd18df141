"""Readers under hostile input: every broken file of the datasets' own formats fails with a
ReaderError naming the file or record (so on_error="skip" can skip it), sizes in headers are
checked before anything is allocated, and table structure is checked when a source opens."""
import json
import re
import shutil
import struct
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from formats import write_kitti, write_nuscenes, write_waymo
from largead_jax.data.readers.common import ReaderError
from largead_jax.data.sources import load_source
from largead_jax.data.synthetic.profiles import get_profile


def _frames(profile, n=2, seed=5):
    src = load_source(f"synthetic:{profile}", num_scenes=1, frames_per_scene=n, seed=seed)
    return [src[i] for i in range(n)]


@pytest.fixture(scope="module")
def kitti(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    write_kitti(root, "00", _frames("kitti_like", 3))
    return root


@pytest.fixture(scope="module")
def nusc(tmp_path_factory):
    root = tmp_path_factory.mktemp("nusc")
    f = _frames("nuscenes_like", 2)
    write_nuscenes(root, {"scene-0001": f, "scene-0002": f[:1]})
    (root / "splits.json").write_text(json.dumps({"train": ["scene-0001", "scene-0002"], "val": []}))
    return root


def _copy(src, tmp_path, name="d"):
    return Path(shutil.copytree(src, tmp_path / name))


def _kitti(root):
    return load_source("semantickitti", root, "train", sequences=[0])


def _nusc(root):
    return load_source("nuscenes", root, "train", split_file=str(root / "splits.json"))


# ------------------------------------------------------------------- frame checks (KITTI layout)
def test_points_poses_scans_and_images_are_checked(kitti, tmp_path):
    root = _copy(kitti, tmp_path)
    d = root / "sequences" / "00"
    scan = d / "velodyne" / "000000.bin"
    good = scan.read_bytes()
    pts = np.frombuffer(good, "<f4").reshape(-1, 4).copy()
    pts[7, 0] = 5000.0  # a point 5 km away
    pts.tofile(scan)
    with pytest.raises(ReaderError, match=r"000000\.bin: 1 points beyond 250 m \(first at row 7"):
        _kitti(root)[0]
    scan.write_bytes(good)
    poses = (d / "poses.txt").read_text().splitlines()
    nan = poses[0].split()
    nan[3] = "nan"
    (d / "poses.txt").write_text("\n".join([" ".join(nan)] + poses[1:]) + "\n")
    with pytest.raises(ReaderError, match=r"poses\.txt: pose of scan 0 \(line 1\) is not rigid"):
        _kitti(root)[0]
    sheared = poses[0].split()
    sheared[1] = "0.5"  # R no longer orthonormal
    (d / "poses.txt").write_text("\n".join([" ".join(sheared)] + poses[1:]) + "\n")
    with pytest.raises(ReaderError, match="not rigid"):
        _kitti(root)[0]
    (d / "poses.txt").write_text("\n".join(poses) + "\n")
    (d / "velodyne" / "000001.bin").write_bytes(b"")
    (d / "labels" / "000001.label").write_bytes(b"")
    with pytest.raises(ReaderError, match=r"000001\.bin: empty scan"):
        _kitti(root)[1]
    import cv2

    cv2.imwrite(str(d / "image_2" / "000002.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ReaderError, match=r"000002\.bin: camera image_2 image is 8x8, smaller than 32"):
        _kitti(root)[2]


def test_kitti_scans_are_matched_to_poses_times_and_masks_by_number(kitti, tmp_path):
    """With scan 1 removed, scan 2 keeps pose line 3, its timestamp line and its item name (and so
    its VFM masks and its place in temporal groups); before, it took scan 1's."""
    root = _copy(kitti, tmp_path)
    d = root / "sequences" / "00"
    full = _kitti(root)
    want = full[2]
    (d / "times.txt").write_text("".join(f"{0.1037 * k:.6f}\n" for k in range(3)))
    for f in (d / "velodyne" / "000001.bin", d / "labels" / "000001.label", d / "image_2" / "000001.png"):
        f.unlink()
    src = _kitti(root)
    assert len(src) == 2 and src.item_name(1) == "00_000002"
    got = src[1]
    np.testing.assert_array_equal(got.pose, want.pose)
    assert got.item == "00_000002" and got.index == 2 and got.timestamp == pytest.approx(0.2074)
    from largead_jax.prepared.temporal import temporal_groups

    assert temporal_groups([src.item_name(i) for i in range(len(src))], 2) == []   # 0 and 2 are no pair
    lines = (d / "poses.txt").read_text().splitlines()
    (d / "poses.txt").write_text("\n".join(lines[:2]) + "\n")                    # no line for scan 2
    with pytest.raises(ReaderError, match=r"000002\.bin: no pose in .*poses\.txt \(it has 2 lines; scan 2 needs line 3\)"):
        _kitti(root)[1]
    (d / "poses.txt").write_text("\n".join(lines) + "\n")
    (d / "times.txt").write_text("0.0\n0.1\n")
    with pytest.raises(ReaderError, match=r"000002\.bin: no finite timestamp in .*times\.txt"):
        _kitti(root)[1]
    (d / "times.txt").unlink()
    (d / "velodyne" / "scan_b.bin").write_bytes(b"")
    with pytest.raises(ReaderError, match=r"scan_b\.bin: a scan's name must be its number"):
        _kitti(root)


def test_every_metadata_file_a_reader_opens_must_be_a_regular_file(kitti, tmp_path):
    """Calibration, poses, timestamps and label maps are checked as scans are: a pipe (a table
    that never ends) or a folder is refused by name before it is read."""
    import os

    from largead_jax.data.readers.kitti_format import load_label_map

    root = _copy(kitti, tmp_path)
    d = root / "sequences" / "00"
    for name, what in (("calib.txt", "calibration file"), ("poses.txt", "poses file"), ("times.txt", "timestamps")):
        keep = d / f"{name}.keep"
        if (d / name).exists():
            (d / name).rename(keep)
        os.mkfifo(d / name)
        with pytest.raises(ReaderError, match=rf"{re.escape(name)}: {what} is not a regular file"):
            _kitti(root)[0]
        (d / name).unlink()
        if keep.exists():
            keep.rename(d / name)
    os.mkfifo(tmp_path / "map.yaml")
    with pytest.raises(ReaderError, match=r"map\.yaml: label-map file is not a regular file"):
        load_label_map(tmp_path / "map.yaml")
    (tmp_path / "deep.json").write_text("[" * 50_000 + "]" * 50_000)
    with pytest.raises(ReaderError, match=r"deep\.json: unparsable label map"):
        load_label_map(tmp_path / "deep.json")


def test_skip_covers_every_failure_rewrites_its_list_and_refuses_an_all_bad_source(kitti, tmp_path, caplog):
    import logging

    from largead_jax.prepared.prepare import prepare
    from test_readers import _kitti_config

    root = _copy(kitti, tmp_path)
    d = root / "sequences" / "00"
    (d / "velodyne" / "000001.bin").write_bytes(b"")
    (d / "labels" / "000001.label").write_bytes(b"")
    c = _kitti_config(root, "skip")
    with caplog.at_level(logging.WARNING):
        data = prepare(c, tmp_path / "w", splits=("train",), progress=False)
    out = data / "semantickitti" / "train"
    assert [r["item"] for r in json.loads((out / "skipped.json").read_text())] == ["00_000001"]
    assert sorted(p.stem for p in (out / "done").glob("*.json")) == ["00_000000", "00_000002"]
    shutil.copy(kitti / "sequences" / "00" / "velodyne" / "000001.bin", d / "velodyne" / "000001.bin")
    shutil.copy(kitti / "sequences" / "00" / "labels" / "000001.label", d / "labels" / "000001.label")
    prepare(c, tmp_path / "w", splits=("train",), progress=False)  # fixed: prepared, and off the list
    assert not (out / "skipped.json").exists() and len(list((out / "done").glob("*.json"))) == 3
    for k in range(3):
        (d / "velodyne" / f"{k:06d}.bin").write_bytes(b"")
    with pytest.raises(ReaderError, match="the first frames cannot be read"):   # before any work (source_check)
        prepare(c, tmp_path / "w3", splits=("train",), progress=False)


def test_an_item_is_redone_when_one_of_its_input_files_changes(kitti, tmp_path):
    """A rewritten label file redoes its item only; a file that appears (times.txt, which every
    scan of the sequence reads) redoes them all; untouched items keep their files."""
    from largead_jax.prepared.cache import PreparedSource
    from largead_jax.prepared.prepare import prepare
    from test_readers import _kitti_config

    root = _copy(kitti, tmp_path)
    d = root / "sequences" / "00"
    c = _kitti_config(root, "raise")
    data = prepare(c, tmp_path / "w", splits=("train",), progress=False)
    frames = data / "semantickitti" / "train" / "frames"
    stamp = {p.name: p.stat().st_mtime_ns for p in frames.iterdir()}
    lab = np.fromfile(d / "labels" / "000001.label", "<u4")
    lab[:100] = 40                                               # raw 40 = road (class 9)
    time.sleep(0.01)
    lab.tofile(d / "labels" / "000001.label")
    prepare(c, tmp_path / "w", splits=("train",), progress=False)
    now = {p.name: p.stat().st_mtime_ns for p in frames.iterdir()}
    assert [n for n in sorted(now) if now[n] != stamp[n]] == ["00_000001.npz"]
    assert (PreparedSource(data, "train", "semantickitti")[1].labels[:100] == 9).all()
    (d / "times.txt").write_text("".join(f"{0.1 * k:.3f}\n" for k in range(3)))
    prepare(c, tmp_path / "w", splits=("train",), progress=False)
    assert all(p.stat().st_mtime_ns != now[p.name] for p in frames.iterdir())


def test_a_failure_of_any_kind_in_one_frame_is_a_skippable_reader_error(nusc, tmp_path):
    """A zero quaternion (the frame contract's ValueError), a missing record key (KeyError) and
    an empty file name (IsADirectoryError before) all become ReaderErrors naming the record."""
    from largead_jax.prepared.prepare import prepare
    from largead_jax.defaults import base_config, dataset_source
    import ml_collections as mlc

    root = _copy(nusc, tmp_path)
    t = root / "v1.0-mini"
    ego = json.loads((t / "ego_pose.json").read_text())
    ego[0]["rotation"] = [0, 0, 0, 0]
    (t / "ego_pose.json").write_text(json.dumps(ego))
    with pytest.raises(ReaderError, match=r"ego_pose\.json: record .*not a unit quaternion"):
        _nusc(root)[0]
    ego[0]["rotation"] = [1, 0, 0, 0]
    del ego[0]["translation"]
    (t / "ego_pose.json").write_text(json.dumps(ego))
    with pytest.raises(ReaderError, match="translation"):
        _nusc(root)[0]
    (t / "ego_pose.json").write_text(json.dumps(json.loads((nusc / "v1.0-mini" / "ego_pose.json").read_text())))
    sd = json.loads((t / "sample_data.json").read_text())
    cam = next(r for r in sd if r["filename"].endswith(".jpg"))
    cam["filename"] = ""
    (t / "sample_data.json").write_text(json.dumps(sd))
    src = _nusc(root)
    bad = next(i for i in range(len(src)) if src.items[i][2] == cam["sample_token"])
    with pytest.raises(ReaderError, match="empty file name"):
        src[bad]
    c = base_config()
    c.data.sources = mlc.ConfigDict(dict(n=dataset_source("nuscenes", root, on_error="skip",
                                                          split_file=str(root / "splits.json"))))
    c.data.superpixel_kinds = ("slic",)
    c.data.temporal.enabled = False
    c.data.prepare_workers = 1
    data = prepare(c, tmp_path / "w", splits=("train",), progress=False)
    skipped = json.loads((data / "nuscenes" / "train" / "skipped.json").read_text())
    assert [r["skipped"] for r in skipped] == [bad] and "empty file name" in skipped[0]["error"]


# -------------------------------------------------------------------------- nuScenes tables
def _edit(root, table, fn):
    p = root / "v1.0-mini" / f"{table}.json"
    rows = json.loads(p.read_text())
    fn(rows)
    p.write_text(json.dumps(rows))
    return rows


def test_nuscenes_table_structure_is_checked(nusc, tmp_path):
    # sample.json: scene-0001's two samples, then scene-0002's one
    root = _copy(nusc, tmp_path, "loop")
    _edit(root, "sample", lambda rows: rows[1].update(next=rows[0]["token"]))  # frame 1 -> frame 0: a cycle
    t = time.perf_counter()
    with pytest.raises(ReaderError, match="next chain of scene scene-0001 loops"):
        _nusc(root)
    assert time.perf_counter() - t < 5
    root = _copy(nusc, tmp_path, "self")
    _edit(root, "sample", lambda rows: rows[0].update(next=rows[0]["token"]))
    with pytest.raises(ReaderError, match="loops"):
        _nusc(root)
    root = _copy(nusc, tmp_path, "cross")
    _edit(root, "sample", lambda rows: rows[1].update(next=rows[2]["token"]))  # into scene-0002's sample
    with pytest.raises(ReaderError, match="belongs to scene"):
        _nusc(root)
    root = _copy(nusc, tmp_path, "dup_sample")
    _edit(root, "sample", lambda rows: rows.append(dict(rows[0])))
    with pytest.raises(ReaderError, match=r"sample\.json: duplicate token"):
        _nusc(root)
    root = _copy(nusc, tmp_path, "dup_cs")
    _edit(root, "calibrated_sensor", lambda rows: rows.append(dict(rows[0], translation=[97.0, 0, 0])))
    with pytest.raises(ReaderError, match=r"calibrated_sensor\.json: duplicate token"):
        _nusc(root)
    root = _copy(nusc, tmp_path, "dup_name")
    _edit(root, "scene", lambda rows: rows[1].update(name=rows[0]["name"]))
    with pytest.raises(ReaderError, match=r"scene\.json: duplicate name 'scene-0001'"):
        _nusc(root)


def test_file_names_stay_inside_the_dataset_and_name_regular_files(nusc, tmp_path):
    root = _copy(nusc, tmp_path)
    outside = tmp_path / "x.pcd.bin"
    shutil.copy(next((root / "samples" / "LIDAR_TOP").iterdir()), outside)
    sd = _edit(root, "sample_data", lambda rows: next(r for r in rows if r["filename"].endswith(".pcd.bin"))
               .update(filename="../x.pcd.bin"))
    del sd
    with pytest.raises(ReaderError, match="outside the dataset folder"):
        _nusc(root)[0]
    (root / "zero").symlink_to("/dev/zero")  # a link out of the dataset: refused as outside
    _edit(root, "sample_data", lambda rows: next(r for r in rows if r["filename"] == "../x.pcd.bin")
          .update(filename="zero"))
    with pytest.raises(ReaderError, match="'zero' is outside the dataset folder"):
        _nusc(root)[0]
    import os

    os.mkfifo(root / "pipe")  # inside, but not a file (reading it would block for ever)
    _edit(root, "sample_data", lambda rows: next(r for r in rows if r["filename"] == "zero").update(filename="pipe"))
    with pytest.raises(ReaderError, match="pipe: point file is not a regular file"):
        _nusc(root)[0]


def test_nuscenes_images_and_intrinsics_are_cross_checked(nusc, tmp_path):
    import cv2

    root = _copy(nusc, tmp_path)
    sd = json.loads((root / "v1.0-mini" / "sample_data.json").read_text())
    cam = next(r for r in sd if r["filename"].endswith(".jpg"))
    ok, buf = cv2.imencode(".jpg", np.zeros((1, 1, 3), np.uint8))
    (root / cam["filename"]).write_bytes(buf.tobytes())
    with pytest.raises(ReaderError, match="image is 1x1, the calibration says 225x400"):
        _nusc(root)[0]
    # a JPEG header claiming 20000 x 20000: refused from its header, nothing decoded
    sof = b"\xff\xd8" + b"\xff\xc0" + struct.pack(">HBHHB", 11, 8, 20000, 20000, 3) + b"\x00" * 9 + b"\xff\xd9"
    (root / cam["filename"]).write_bytes(sof)
    with pytest.raises(ReaderError, match="20000x20000 image is larger than"):
        _nusc(root)[0]
    shutil.copy(nusc / cam["filename"], root / cam["filename"])
    _edit(root, "calibrated_sensor", lambda rows: next(r for r in rows if r["token"] == cam["calibrated_sensor_token"])
          .update(camera_intrinsic=[[0, 0, 0], [0, 0, 0], [0, 0, 0]]))
    with pytest.raises(ReaderError, match="intrinsics .* do not project"):
        _nusc(root)[0]


# ----------------------------------------------------------------------------- VFM mask files
def _png_header(w, h):
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0)) + chunk(b"IEND", b"")


def test_mask_sizes_are_checked_before_anything_is_allocated(tmp_path):
    from largead_jax.superpixels.vfm_files import VFMFileError, load_vfm_masks
    from largead_jax.superpixels.vfm_import import decode_rle, sam_masks_to_ids

    t = time.perf_counter()
    with pytest.raises(ValueError, match="100000x100000 is not a plausible image"):
        decode_rle({"size": [100000, 100000], "counts": [10 ** 10]})
    with pytest.raises(ValueError, match="differs from the image"):
        sam_masks_to_ids([{"segmentation": {"size": [5000, 5000], "counts": [25_000_000]}}], (188, 620))
    with pytest.raises(ValueError, match="70000 masks do not fit 16-bit"):
        sam_masks_to_ids([{"segmentation": {"size": [188, 620], "counts": [116560]}}] * 70000, (188, 620))
    (tmp_path / "seem").mkdir()
    (tmp_path / "seem" / "x_000000_cam.png").write_bytes(_png_header(20000, 20000))
    (tmp_path / "seem" / "x_000000_cam.json").write_text("[]")
    with pytest.raises(VFMFileError, match=r"x_000000_cam\.png: id map \(20000, 20000\) differs"):
        load_vfm_masks(tmp_path, "seem", "x_000000", "cam", (188, 620))
    assert time.perf_counter() - t < 5


def test_rle_counts_that_wrap_int64_or_leave_the_image_are_refused(tmp_path):
    """Four runs of 2**62 plus h*w sum to h*w in int64: decoding them wrote past the mask
    (a segfault, even with on_error="skip"). Every count is checked in exact integers."""
    from largead_jax.superpixels.vfm_files import VFMFileError, load_vfm_masks
    from largead_jax.superpixels.vfm_import import decode_rle

    h, w = 4, 5
    with pytest.raises(ValueError, match=r"RLE count 0 is 4611686018427387904, outside 0\.\.20"):
        decode_rle({"size": [h, w], "counts": [2 ** 62] * 4 + [h * w]})
    with pytest.raises(ValueError, match="outside 0..20"):
        decode_rle({"size": [h, w], "counts": [-(2 ** 63), 2 ** 63 + 20]})
    with pytest.raises(ValueError, match="not an integer"):
        decode_rle({"size": [h, w], "counts": [10.0, 10]})
    with pytest.raises(ValueError, match="22 RLE counts for 20 pixels"):
        decode_rle({"size": [h, w], "counts": [0] * 22})
    # the compressed form: a count of 9 chars (45 bits), a char outside the alphabet, a cut string
    for bad, what in (("o" * 8 + "0", "is too long"), ("1\x7f", "is not an RLE char"), ("o", "ends early")):
        with pytest.raises(ValueError, match=what):
            decode_rle({"size": [h, w], "counts": bad})
    (tmp_path / "sam").mkdir()
    (tmp_path / "sam" / "x_000000_cam.json").write_text(
        json.dumps([{"segmentation": {"size": [h, w], "counts": [2 ** 62] * 4 + [h * w]}}]))
    with pytest.raises(VFMFileError, match=r"x_000000_cam\.json: RLE count 0 .* outside"):
        load_vfm_masks(tmp_path, "sam", "x_000000", "cam", (h, w))


def test_vfm_classes_are_checked_against_the_class_count_at_prepare_time(kitti, tmp_path):
    import cv2

    from largead_jax.prepared.prepare import prepare
    from test_readers import _kitti_config

    vfm = tmp_path / "vfm" / "seem"
    vfm.mkdir(parents=True)
    for k in range(3):  # SEEM's own COCO category ids run up to 200
        cv2.imwrite(str(vfm / f"00_{k:06d}_image_2.png"), np.full((188, 620), 7, np.uint16))
        (vfm / f"00_{k:06d}_image_2.json").write_text(json.dumps([{"id": 7, "category_id": 151}]))
    c = _kitti_config(kitti, "raise")
    c.data.sources.kitti.vfm_dir = str(tmp_path / "vfm")
    c.data.superpixel_kinds = ("seem",)
    with pytest.raises(ReaderError, match=r"class 151 outside 0\.\.15 \(loss\.cdp\.num_classes"):
        prepare(c, tmp_path / "w", splits=("train",), progress=False)
    c.loss.cdp.num_classes = 201
    prepare(c, tmp_path / "w", splits=("train",), progress=False)


# ------------------------------------------------------------------------------------ Waymo v2
@pytest.fixture(scope="module")
def waymo(tmp_path_factory):
    pytest.importorskip("pyarrow")
    root = tmp_path_factory.mktemp("waymo")
    write_waymo(root, "training", "seg", _frames("waymo_like", 4), get_profile("waymo_like"))
    return root


def _rewrite(path, fn):
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = pq.read_table(path).to_pylist()
    fn(rows)
    pq.write_table(pa.Table.from_pylist(rows), path)


def test_waymo_reads_one_row_group_per_frame(waymo, monkeypatch):
    """Memory follows the row groups: reading a frame decodes one group of the lidar file, not
    the segment (a 199-frame segment costs what a 4-frame one does)."""
    import pyarrow.parquet as pq

    reads = []
    orig = pq.ParquetFile.read_row_group

    def counting(self, i, columns=None, **kw):
        t = orig(self, i, columns=columns, **kw)
        reads.append((tuple(columns or ()), t.num_rows))
        return t

    src = load_source("waymo", waymo, "train", cameras=False)
    monkeypatch.setattr(pq.ParquetFile, "read_row_group", counting)
    src[2]
    value_reads = [r for r in reads if any(".values" in c for c in r[0])]
    assert len(value_reads) == 2 and all(n == 1 for _, n in value_reads)  # range image + labels, one frame each


def test_waymo_row_group_sizes_are_bounded_before_reading(waymo, monkeypatch):
    """The uncompressed size a parquet's metadata claims for a row group is checked before pyarrow
    allocates it (here with the bound lowered below the fixture's real size)."""
    from largead_jax.data.readers import waymo as W

    monkeypatch.setattr(W, "MAX_ROW_GROUP_BYTES", 100)
    with pytest.raises(ReaderError, match=r"lidar/.*\.parquet: row group 0 claims [1-9]\d{2,} uncompressed bytes"):
        load_source("waymo", waymo, "train", cameras=False)[0]


def test_waymo_conventions_and_cross_checks(waymo, tmp_path):
    from largead_jax.data.readers import waymo as W

    H = 64
    inc = W.bin_centre_inclinations(-0.3, 0.05, H)  # the toolkit's compute_inclination: bin centres
    np.testing.assert_allclose(inc[[0, -1]], [-0.3 + 0.5 / H * 0.35, 0.05 - 0.5 / H * 0.35])
    root = _copy(waymo, tmp_path)
    cal = root / "training" / "lidar_calibration" / "seg.parquet"
    _rewrite(cal, lambda rows: rows[0].update({f"{W.CALIB}.beam_inclination.values": [],
                                               f"{W.CALIB}.beam_inclination.min": 0.1,
                                               f"{W.CALIB}.beam_inclination.max": -0.3}))
    with pytest.raises(ReaderError, match="min 0.1 must be below max -0.3"):
        load_source("waymo", root, "train")[0]
    root = _copy(waymo, tmp_path, "dup")
    _rewrite(root / "training" / "lidar" / "seg.parquet", lambda rows: rows[1].update({W.TS: rows[0][W.TS]}))
    with pytest.raises(ReaderError, match="two frames with one timestamp"):
        load_source("waymo", root, "train")
    for bad in (99, -5):
        root = _copy(waymo, tmp_path, f"lab{bad}")

        def label(rows, bad=bad):
            v = np.asarray(rows[0][f"{W.SEG_RI}.values"]).reshape(-1, 2)
            v[np.flatnonzero(v[:, 1] > 0)[0], 1] = bad
            rows[0][f"{W.SEG_RI}.values"] = v.ravel().tolist()

        _rewrite(root / "training" / "lidar_segmentation" / "seg.parquet", label)
        with pytest.raises(ReaderError, match=f"label {bad} outside the 23 classes|negative"):
            load_source("waymo", root, "train", cameras=False)[0]
    root = _copy(waymo, tmp_path, "size")
    _rewrite(root / "training" / "camera_calibration" / "seg.parquet", lambda rows: rows[0].update(
        {f"{W.CCAL}.width": 100}))
    with pytest.raises(ReaderError, match="camera 1 at .*image is 256x384, the calibration says 256x100"):
        load_source("waymo", root, "train")[0]
