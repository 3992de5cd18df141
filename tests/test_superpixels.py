import numpy as np
import pytest

from largead_jax.data.projection import project_frame
from largead_jax.superpixels import decode_rle, panoptic_to_ids, sam_masks_to_ids, slic_superpixels, superpoints
from largead_jax.superpixels import simulated_vfm as sv
from largead_jax.superpixels.simulated_vfm import simulated_vfm
from largead_jax.superpixels.vfm_import import encode_rle


def test_rle_decoding_hand_example():
    # 3x2 mask, column-major: col0 = [0,1,1], col1 = [1,0,0] -> flat [0,1,1,1,0,0] -> runs 1,3,2
    mask = decode_rle({"size": [3, 2], "counts": [1, 3, 2]})
    np.testing.assert_array_equal(mask, [[False, True], [True, False], [True, False]])
    # starting with ones needs a leading zero run
    np.testing.assert_array_equal(decode_rle({"size": [1, 2], "counts": [0, 1, 1]}), [[True, False]])


def test_rle_roundtrip_and_compressed_string():
    rng = np.random.default_rng(0)
    m = rng.random((17, 23)) > 0.6
    np.testing.assert_array_equal(decode_rle(encode_rle(m)), m)
    # pycocotools' compressed form of the 3x2 example above (counts 1,3,2)
    np.testing.assert_array_equal(decode_rle({"size": [3, 2], "counts": "132"}), decode_rle({"size": [3, 2], "counts": [1, 3, 2]}))
    with pytest.raises(ValueError, match="sum"):
        decode_rle({"size": [3, 3], "counts": [1, 2]})


def test_sam_import_paints_small_over_large_and_marks_uncovered():
    big = np.zeros((6, 6), bool)
    big[:4, :4] = True
    small = np.zeros((6, 6), bool)
    small[1:3, 1:3] = True
    masks = [{"segmentation": encode_rle(small), "area": 4}, {"segmentation": big, "area": 16}]
    ids = sam_masks_to_ids(masks)
    assert ids.dtype == np.int32
    assert ids[0, 0] == 0 and ids[1, 1] == 1          # large painted first, small on top
    assert (ids[4:, :] == -1).all() and (ids[:, 4:] == -1).all()
    assert sorted(np.unique(ids).tolist()) == [-1, 0, 1]


def test_sam_import_more_than_255_masks_does_not_wrap():
    masks = []
    for k in range(300):
        m = np.zeros((20, 20), bool)
        m.flat[k] = True
        masks.append({"segmentation": m, "area": 1})
    ids = sam_masks_to_ids(masks)
    assert len(np.unique(ids[ids >= 0])) == 300 and ids.max() == 299
    with pytest.raises(ValueError, match="shape"):
        sam_masks_to_ids([{"segmentation": np.zeros((5, 5), bool)}, {"segmentation": np.zeros((4, 5), bool)}])


def test_panoptic_import():
    idm = np.array([[0, 7, 7], [3, 3, 0]])
    ids, cls = panoptic_to_ids(idm, [{"id": 3, "category_id": 11}, {"id": 7, "category_id": 2}])
    np.testing.assert_array_equal(ids, [[-1, 1, 1], [0, 0, -1]])
    np.testing.assert_array_equal(cls, [11, 2])
    with pytest.raises(ValueError, match="segments_info"):
        panoptic_to_ids(idm, [{"id": 3, "category_id": 1}])


def test_slic_parameters_and_coverage(nusc_frames):
    img = nusc_frames[0].cameras[0].image
    ids = slic_superpixels(img)
    assert ids.shape == img.shape[:2] and ids.min() == 0
    assert 60 < ids.max() + 1 < 400
    np.testing.assert_array_equal(np.unique(ids), np.arange(ids.max() + 1))


def test_simulated_vfm_modes(nusc_frames):
    cam = nusc_frames[0].cameras[0]
    sam, none = simulated_vfm(cam, "sam", seed=1)
    seem, cls = simulated_vfm(cam, "seem", seed=1)
    assert none is None and cls is not None and len(cls) == seem.max() + 1
    assert sam.max() > seem.max()  # SAM-like is the finer of the two
    assert set(cls.tolist()) <= set(range(len(sv.VOCABULARY)))  # SEEM's own vocabulary, not the labels
    np.testing.assert_array_equal(simulated_vfm(cam, "sam", seed=1)[0], sam)  # seeded per image
    assert not np.array_equal(simulated_vfm(cam, "sam", seed=2)[0], sam)
    with pytest.raises(ValueError, match="mode"):
        simulated_vfm(cam, "nope")


def _exact(monkeypatch, **consts):
    """Rules without boundary noise and small-mask filtering (plus overrides), to test them exactly."""
    for k, v in dict(SAM_BOUNDARY_PX=0.0, SEEM_BOUNDARY_PX=0.0, SAM_MIN_AREA=0.0, SEEM_MIN_AREA=0.0, **consts).items():
        monkeypatch.setattr(sv, k, v)


def test_sam_rules_object_or_part_level(nusc_frames, monkeypatch):
    cam = nusc_frames[0].cameras[0]
    obj = (cam.part >= 1000) & (cam.part < 10_000_000)
    prim = np.where(obj, (cam.part - 1000) // 8, -1)
    _exact(monkeypatch, SAM_WHOLE_OBJECT=1.0)
    ids, _ = simulated_vfm(cam, "sam", seed=0)
    things = [i for i in np.unique(cam.instance) if i > 0]
    assert things
    for i in things:  # a whole instance is one mask, and that mask is nothing else
        (k,) = np.unique(ids[cam.instance == i])
        assert (cam.instance[ids == k] == i).all()
    _exact(monkeypatch, SAM_WHOLE_OBJECT=0.0, SAM_FACE_SPLIT=0.0)
    ids, _ = simulated_vfm(cam, "sam", seed=0)
    for p in np.unique(prim[obj]):  # part level: one mask per primitive
        (k,) = np.unique(ids[prim == p])
        assert (prim[ids == k] == p).all()
    assert ((ids < 0) == (cam.semantic < 0)).all()  # only the sky is uncovered without the area filter


def test_seem_rules_instances_and_vocabulary(nusc_frames, monkeypatch):
    cam = nusc_frames[0].cameras[0]
    _exact(monkeypatch)
    ids, cls = simulated_vfm(cam, "seem", seed=0)
    for k in range(len(cls)):
        m = ids == k
        inst = np.unique(cam.instance[m])
        true = np.unique(cam.semantic[m])
        if inst.max() > 0 and len(inst) == 1:  # a thing mask: one instance, named by its class's table
            names = {n for n, _ in sv.CONFUSION[int(true[0])]}
            assert sv.VOCABULARY[cls[k]] in names
        else:  # a stuff mask: every true class in it may be called this name
            for t in true:
                if t in sv.CONFUSION and not np.isin(t, sv.C.THING_CLASSES):
                    assert sv.VOCABULARY[cls[k]] in {n for n, _ in sv.CONFUSION[int(t)]} or t in (sv.C.POLE, sv.C.SIGN)


def test_seem_confusions_follow_the_table():
    """Names drawn for 400 car instances (hand-made buffers) follow CONFUSION: ~92% car, ~8% truck."""
    from largead_jax.data.frame import Camera

    n = 20
    inst = (np.arange(n * n).reshape(n, n) + 1).repeat(6, 0).repeat(6, 1).astype(np.int32)
    sem = np.full(inst.shape, sv.C.CAR, np.int32)
    cam = Camera("x", np.zeros(inst.shape + (3,), np.uint8), np.eye(3), np.eye(4), semantic=sem, instance=inst,
                 part=1000 + (inst - 1) * 8)
    monkeypatch = pytest.MonkeyPatch()
    for k in ("SEEM_BOUNDARY_PX", "SEEM_MIN_AREA"):
        monkeypatch.setattr(sv, k, 0.0)
    try:
        names = np.concatenate([simulated_vfm(cam, "seem", seed=s)[1] for s in range(2)])
    finally:
        monkeypatch.undo()
    assert len(names) == 2 * n * n
    share = np.mean(names == sv.VOCABULARY.index("car"))
    assert abs(share - 0.92) < 0.03 and set(names.tolist()) <= {sv.VOCABULARY.index("car"), sv.VOCABULARY.index("truck")}


def test_superpoints_per_image_ids_are_disjoint_and_stable(nusc_frames):
    f = nusc_frames[0]
    projs = project_frame(f)
    maps = [simulated_vfm(c, "sam")[0] for c in f.cameras]
    sp = superpoints(f.num_points, projs, maps, id_mode="per_image")
    ranges = [(m[m >= 0].min(), m[m >= 0].max()) for m in sp.pixel_ids]
    for (a0, a1), (b0, b1) in zip(ranges, ranges[1:]):
        assert a1 < b0  # image c's ids all below image c+1's
    assert sp.num_segments == ranges[-1][1] + 1
    # a point's superpoint is the id at its pixel in the first camera that sees it
    seen = np.zeros(f.num_points, bool)
    for proj, m in zip(projs, sp.pixel_ids):
        first = ~seen[proj.point_idx]
        np.testing.assert_array_equal(sp.point_ids[proj.point_idx[first]], m[proj.pixels[first, 0], proj.pixels[first, 1]])
        seen[proj.point_idx] = True
    assert (sp.point_ids[~seen] == -1).all()
    again = superpoints(f.num_points, projs, maps, id_mode="per_image")
    np.testing.assert_array_equal(again.point_ids, sp.point_ids)


def test_superpoints_per_class_pools_across_cameras(nusc_frames):
    f = nusc_frames[0]
    projs = project_frame(f)
    maps = [simulated_vfm(c, "seem", seed=0)[0] for c in f.cameras]
    # each mask's class: the majority true class of its pixels (an oracle naming, so the pooling is testable)
    classes = [np.array([np.bincount(np.maximum(c.semantic[m == k], 0)).argmax() for k in range(m.max() + 1)])
               for c, m in zip(f.cameras, maps)]
    sp = superpoints(f.num_points, projs, maps, classes, id_mode="per_class")
    matched = sp.point_ids >= 0
    assert matched.mean() > 0.3
    # one superpoint per class: the superpoint's class is the label of (nearly) all its points;
    # parallax and the masks' boundary noise put a few points on a neighbouring surface
    agree = sp.classes[sp.point_ids[matched]] == f.labels[matched]
    assert agree.mean() > 0.85
    assert len(np.unique(sp.point_ids[matched])) == len(np.unique(sp.classes[sp.point_ids[matched]]))
    with pytest.raises(ValueError, match="class"):
        superpoints(f.num_points, projs, maps, None, id_mode="per_class")
    # the static layout a jit step reads: a class's id is the class itself, ids >= capacity dropped and counted
    st = superpoints(f.num_points, projs, maps, classes, id_mode="per_class", capacity=32)
    np.testing.assert_array_equal(st.point_ids >= 0, matched)
    np.testing.assert_array_equal(st.point_ids[matched], sp.classes[sp.point_ids[matched]])
    small = superpoints(f.num_points, projs, maps, classes, id_mode="per_class", capacity=8)
    assert small.dropped == sum(len({int(c) for c in cl if c >= 8}) for cl in classes) > 0
    assert small.point_ids.max() < 8


def test_working_resolution_keeps_aspect_and_never_enlarges():
    from largead_jax.superpixels.kinds import working_hw

    # nuScenes' 1600 x 900 at 4 x 160 x 288 = 184,320 pixels: scale sqrt(184320 / 1.44e6) = 0.3578
    assert working_hw((900, 1600), 184_320) == (322, 572)
    assert working_hw((375, 1242), 184_320) == (236, 781)          # KITTI's colour camera: 0.6296
    assert working_hw((225, 400), 184_320) == (225, 400)           # the embedded cameras are below it
    assert working_hw((900, 1600), 0) == (900, 1600)               # 0: full resolution


def test_superpixels_at_the_working_resolution_are_the_full_ones_shrunk(tmp_path):
    import json

    import cv2

    from largead_jax.data.frame import Camera, Frame
    from largead_jax.superpixels.kinds import resize_ids, superpixel_maps

    rng = np.random.default_rng(0)
    h, w = 450, 800
    yy, xx = np.mgrid[:h, :w]
    img = np.zeros((h, w, 3), np.uint8)
    img[(xx // 100 + yy // 75) % 2 == 1] = (200, 40, 40)             # a checkerboard: edges SLIC must find
    img = np.clip(img + rng.normal(0, 4, img.shape), 0, 255).astype(np.uint8)
    K = np.array([[400.0, 0, w / 2], [0, 400, h / 2], [0, 0, 1]])
    cam = Camera("CAM_FRONT", img, K, np.eye(4))
    frame = Frame(points=np.zeros((1, 3)), features=np.zeros((1, 1)), cameras=[cam], pose=np.eye(4), timestamp=0.0,
                  source="nuscenes", sequence="s", index=0)
    settings = dict(n_segments=48, compactness=10.0, sigma=1.0, max_pixels=200 * 355)
    (small,), _ = superpixel_maps(frame, "slic", settings)
    assert small.shape == (200, 355)
    # every superpixel of the shrunk map stays inside one checker square once scaled back up
    up = resize_ids(small, (h, w))
    square = (yy // 75) * 8 + xx // 100
    pure = [np.bincount(square[up == k]).max() / (up == k).sum() for k in np.unique(up)]
    assert np.median(pure) > 0.95
    # imported SAM masks: painted at full resolution, then shrunk by nearest neighbour
    disc = (xx - 300) ** 2 + (yy - 200) ** 2 < 120 ** 2
    (tmp_path / "sam").mkdir()
    (tmp_path / "sam" / f"{frame.item}_CAM_FRONT.json").write_text(
        json.dumps([{"segmentation": encode_rle(disc), "area": int(disc.sum())}]))
    (m,), _ = superpixel_maps(frame, "sam", settings, vfm_dir=tmp_path)
    assert m.shape == (200, 355)
    want = cv2.resize(disc.astype(np.uint8), (355, 200), interpolation=cv2.INTER_NEAREST).astype(bool)
    np.testing.assert_array_equal(m == 0, want)
