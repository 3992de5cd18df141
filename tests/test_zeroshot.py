"""Zero-shot segmentation: the simulated language teacher's rules, multi-view fusion, the
distillation loss, the prompt classifier, mean class accuracy, and the job end to end."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from largead_jax.data.frame import Camera, Frame
from largead_jax.data.synthetic.classes import CLASS_NAMES
from largead_jax.downstream import language_teacher as LT
from largead_jax.downstream.metrics import mean_class_accuracy
from largead_jax.downstream.zeroshot import cosine_distill_loss, nearest_class


def test_mean_class_accuracy_by_hand():
    conf = np.array([[5, 1, 0, 0],      # ignore row and column: removed
                     [2, 6, 2, 0],      # class 1: 6 of 8 kept points
                     [0, 1, 3, 0],      # class 2: 3 of 4
                     [7, 0, 0, 0]])     # class 3: its only points are labelled ignore... no: predicted ignore
    macc, acc = mean_class_accuracy(conf)
    assert np.isnan(acc[2])             # after the ignore column goes, class 3 has no point left
    np.testing.assert_allclose(acc[:2], [6 / 8, 3 / 4])
    assert macc == pytest.approx((6 / 8 + 3 / 4) / 2)
    macc_all, acc_all = mean_class_accuracy(conf, ignore_index=None)
    np.testing.assert_allclose(acc_all, [5 / 6, 6 / 10, 3 / 4, 0.0])


def test_nearest_class_is_the_largest_cosine_and_never_ignore():
    text = np.array([[1.0, 0.0], [0.0, 2.0], [-1.0, -1.0]])
    feats = np.array([[3.0, 0.1], [0.1, 0.2], [-0.2, -0.3], [0.0, 0.0]])
    assert nearest_class(feats, text).tolist() == [1, 2, 3, 1]   # ids 1.. (0 is the ignore class)


def test_distill_loss_is_one_minus_cosine_over_seen_points_with_finite_gradients():
    pred = jnp.array([[1.0, 0.0], [1.0, 1.0], [0.0, 0.0], [5.0, 5.0]])
    tgt = jnp.array([[0.0, 2.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    mask = jnp.array([True, True, False, False])
    assert float(cosine_distill_loss(pred, tgt, mask)) == pytest.approx((1.0 + 0.0) / 2, abs=1e-6)
    g = jax.grad(lambda p: cosine_distill_loss(p, tgt, mask))(pred)   # a zero row (padding) must not poison it
    assert np.isfinite(np.asarray(g)).all() and np.abs(np.asarray(g)[2:]).max() == 0


def test_fusion_averages_the_views_of_each_point():
    views = [(np.array([0, 2]), np.array([[1.0, 0.0], [0.0, 1.0]])), (np.array([2]), np.array([[1.0, 0.0]]))]
    f, seen = LT.fuse_views(4, 2, views)
    assert seen.tolist() == [True, False, True, False]
    np.testing.assert_allclose(f, [[1, 0], [0, 0], [2 ** -0.5, 2 ** -0.5], [0, 0]], atol=1e-6)


def test_simulated_text_embeddings_are_unit_seeded_by_name_and_order_free():
    t = LT.SimulatedClip(CLASS_NAMES)
    a = t.text_embeddings(["car", "road"])
    b = t.text_embeddings(["road", "car"])
    np.testing.assert_array_equal(a, b[::-1])
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-6)
    assert abs(float(a[0] @ a[1])) < 0.5     # distinct names, nearly orthogonal in 64 dimensions


def _two_class_camera(left: int, right: int, name="CAM_FRONT"):
    sem = np.full((60, 80), left, np.int32)
    sem[:, 40:] = right
    sem[:5] = -1                             # sky rows
    return Camera(name, np.zeros((60, 80, 3), np.uint8), np.eye(3), np.eye(4), semantic=sem)


def test_simulated_pixels_follow_the_rules():
    """Far from the boundary a region's pixels go to its own class unless its draw of alpha
    exceeds 1/2 (then to its confusable class): over many images that happens for about one
    region in six (alpha ~ U(0, 0.6)); near the boundary the blur mixes the two."""
    t = LT.SimulatedClip(CLASS_NAMES)
    car, road = CLASS_NAMES.index("car"), CLASS_NAMES.index("road")
    text = t.text_embeddings(CLASS_NAMES[1:])
    flipped, n = 0, 120
    for k in range(n):
        f = t.pixel_features(_two_class_camera(car, road), f"frame{k}")
        assert f.shape == (60, 80, LT.SIM_DIM)
        np.testing.assert_allclose(np.linalg.norm(f[10:], axis=-1), 1.0, atol=1e-5)
        inner = nearest_class(f[20:50, 5:25].reshape(-1, LT.SIM_DIM), text)   # inside the car half
        major = np.bincount(inner, minlength=len(CLASS_NAMES)).argmax()
        assert major in (car, CLASS_NAMES.index("truck"))
        flipped += major != car
    assert 0.05 < flipped / n < 0.3, flipped
    again = t.pixel_features(_two_class_camera(car, road), "frame0")
    np.testing.assert_array_equal(again, t.pixel_features(_two_class_camera(car, road), "frame0"))
    with pytest.raises(ValueError, match="CAM_X: the simulated language teacher needs the renderer's semantic"):
        t.pixel_features(Camera("CAM_X", np.zeros((4, 4, 3), np.uint8), np.eye(3), np.eye(4)), "f")


def test_simulated_point_features_read_the_pixel_each_point_projects_to():
    cam = _two_class_camera(CLASS_NAMES.index("car"), CLASS_NAMES.index("road"))
    cam.K = np.array([[40.0, 0, 40], [0, 40.0, 30], [0, 0, 1]])
    pts = np.array([[-0.5, 0.0, 2.0], [0.5, 0.25, 2.0], [0.0, 0.0, -3.0]], np.float32)   # the last is behind
    fr = Frame(points=pts, features=np.zeros(3), cameras=[cam], pose=np.eye(4), timestamp=0.0, source="s",
               sequence="q", index=0)
    f, seen = LT.SimulatedClip(CLASS_NAMES).point_features(fr)
    assert seen.tolist() == [True, True, False]
    pix = LT.SimulatedClip(CLASS_NAMES).pixel_features(cam, fr.item)
    np.testing.assert_allclose(f[0], pix[30, 30], atol=1e-6)   # u = 40 * -0.5 / 2 + 40 = 30, v = 30
    np.testing.assert_allclose(f[1], pix[35, 50], atol=1e-6)
    assert not f[2].any()


def test_clip_teacher_samples_its_dense_map_bilinearly(tmp_path):
    """A CLIP teacher (small random open_clip weights) on a one-camera frame: each seen point's
    feature is the dense map read at its pixel's position on the token grid."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("open_clip")
    from open_clip.model import CLIP, CLIPTextCfg, CLIPVisionCfg

    torch.manual_seed(0)
    m = CLIP(embed_dim=16, vision_cfg=CLIPVisionCfg(layers=1, width=64, patch_size=16, image_size=32),
             text_cfg=CLIPTextCfg(context_length=77, vocab_size=49408, width=64, heads=1, layers=1))
    torch.save(m.state_dict(), tmp_path / "clip.pt")
    t = LT.ClipTeacher(str(tmp_path / "clip.pt"), "quick_gelu")
    img = np.random.default_rng(0).integers(0, 256, (48, 64, 3)).astype(np.uint8)
    cam = Camera("C", img, np.array([[32.0, 0, 31.5], [0, 32.0, 23.5], [0, 0, 1]]), np.eye(4))
    pts = np.array([[0.0, 0.0, 1.5], [-0.5, -0.25, 2.0]], np.float32)
    fr = Frame(points=pts, features=np.zeros(2), cameras=[cam], pose=np.eye(4), timestamp=0.0, source="s")
    f, seen = t.point_features(fr)
    fmap = np.asarray(t.dense(img)[0])                              # (3, 4, 16) tokens of 16 x 16 pixels
    assert fmap.shape == (3, 4, 16) and seen.all()
    # point 0 at pixel (u, v) = (31.5, 23.5): token coordinates ((31.5 - 7.5) / 16, (23.5 - 7.5) / 16) = (1.5, 1.0)
    want0 = 0.5 * (fmap[1, 1] + fmap[1, 2])
    # point 1 at (23.5, 19.5): (1.0, 0.75)
    want1 = 0.25 * fmap[0, 1] + 0.75 * fmap[1, 1]
    for got, want in ((f[0], want0), (f[1], want1)):
        np.testing.assert_allclose(got, want / np.linalg.norm(want), atol=1e-5)
    emb = t.text_embeddings(["car", "road"], "a {} in a scene")
    assert emb.shape == (2, 16)
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)


def test_zeroshot_config_problems_are_named(tiny_prepared):
    from largead_jax.config_check import problems

    c, _ = tiny_prepared
    c = c.copy_and_resolve_references()
    c.job = "zeroshot"
    c.zeroshot.update(prompt="no slot", teacher="clip", clip_weights="/nowhere/clip.pt", class_names=("a", "b"))
    got = "\n".join(problems(c))
    assert "zeroshot.prompt: 'no slot' needs a {}" in got
    assert "zeroshot.clip_weights: '/nowhere/clip.pt' is not a file" in got
    assert "zeroshot.class_names: 2 names given, the source has 11 classes" in got


def test_zeroshot_job_scores_every_point_and_writes_eval_json_and_picture(tiny_prepared, tmp_path):
    from largead_jax.main import run
    from largead_jax.prepared.cache import PreparedSource

    c, root = tiny_prepared
    c = c.copy_and_resolve_references()
    c.job = "zeroshot"
    c.probe.source = "nusc"
    c.downstream.update(checkpoint="random")
    c.finetune.update(steps=4, max_points_per_scan=3000, log_every=1, checkpoint_every=2)
    run(c, tmp_path)
    ev = json.loads((tmp_path / "eval.json").read_text())
    assert ev["job"] == "zeroshot" and ev["teacher"]["simulated"] is True and ev["teacher"]["teacher"] == "simulated"
    assert ev["prompt"] == "a {} in a scene" and ev["class_names"][6] == "traffic_sign"
    assert ev["prompts"][6] == "a traffic sign in a scene"
    r = ev["models"]["random_init"]
    val = PreparedSource(root, "val", c.data.sources.nusc.name)
    labelled = sum(int((val[i].labels > 0).sum()) for i in range(len(val)))
    assert r["points"] == labelled                      # every labelled point is scored, camera or not
    assert 0 <= r["miou"] <= 1 and 0 <= r["macc"] <= 1 and set(r["per_class_acc"]) == set(CLASS_NAMES[1:])
    tz = ev["teacher_zero_shot"]
    assert tz["val_points_seen"]["points"] == labelled - r["val_points_out_of_view"]
    assert tz["val_pixels"]["miou"] > 0.2              # the simulated teacher is far above chance (1/11)
    assert (tmp_path / "pictures" / "zeroshot_random_init.png").exists()
    assert list((tmp_path / "zeroshot").glob("teacher_*/val/*.npz"))   # cached teacher features
