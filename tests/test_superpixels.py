import numpy as np
import pytest

from largead_jax.data.projection import project_frame
from largead_jax.superpixels import decode_rle, panoptic_to_ids, sam_masks_to_ids, slic_superpixels, superpoints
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
    sam, none = simulated_vfm(cam, "sam")
    seem, cls = simulated_vfm(cam, "seem")
    assert none is None and cls is not None
    assert sam.max() > seem.max()  # SAM-like over-segments
    assert ((sam < 0) == (cam.semantic < 0)).all()  # sky is uncovered in both
    # every SEEM-like mask holds one class, the one reported for it
    for k in range(seem.max() + 1):
        assert set(np.unique(cam.semantic[seem == k]).tolist()) == {int(cls[k])}
    with pytest.raises(ValueError, match="mode"):
        simulated_vfm(cam, "nope")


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
    out = [simulated_vfm(c, "seem") for c in f.cameras]
    sp = superpoints(f.num_points, projs, [m for m, _ in out], [c for _, c in out], id_mode="per_class")
    matched = sp.point_ids >= 0
    assert matched.mean() > 0.3
    # one superpoint per class: the superpoint's class is the label of (nearly) all its points;
    # camera-LiDAR parallax puts a few points on a neighbouring surface
    agree = sp.classes[sp.point_ids[matched]] == f.labels[matched]
    assert agree.mean() > 0.9
    assert len(np.unique(sp.point_ids[matched])) == len(np.unique(f.labels[matched]))
    with pytest.raises(ValueError, match="class"):
        superpoints(f.num_points, projs, [m for m, _ in out], None, id_mode="per_class")
