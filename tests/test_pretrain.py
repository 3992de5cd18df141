import json

import jax
import numpy as np
import pytest

from conftest import tiny_cfg as _cfg
from largead_jax.data.projection import project_points
from largead_jax.train.loader import PretrainLoader, resize_camera
from largead_jax.train.loop import pretrain


def test_loader_batches_are_static_deterministic_and_pairs_stay_right(tiny_prepared):
    c = _cfg(tiny_prepared)
    ld = PretrainLoader(c, c.data.dataset_dir)
    (a, _), (b, _) = ld.batch(3), ld.batch(3)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)
    other, _ = ld.batch(4)
    assert jax.tree_util.tree_map(np.shape, a) == jax.tree_util.tree_map(np.shape, other)
    assert a.images.shape == (1, 2, 48, 80, 3) and a.pixel_sp.shape == (1, 2, 48, 80)  # (shards, ...)
    # point superpoint ids refer to superpixels of their own image slot
    S = ld.smax
    for slot in range(2):
        pts = a.point_sp[0][a.sparse.point_batch[0] == slot]
        ok = pts[pts >= 0]
        assert ((ok // S) == slot).all()
        assert set(np.unique(ok)) <= set(np.unique(a.pixel_sp[0, slot]))


def test_image_flip_keeps_point_pixel_pairs(tiny_prepared):
    """With flips on, every superpoint id still names a superpixel its point's pixel carries."""
    c = _cfg(tiny_prepared, max_points_per_scan=0)  # cropping would draw other points
    c.pretrain.augment.image_flip = True
    ld = PretrainLoader(c, c.data.dataset_dir)
    entry = ld.sources[0]
    frame = entry.data[0]
    cams = [frame.cameras[0].name]
    c2 = _cfg(tiny_prepared, max_points_per_scan=0)
    c2.pretrain.augment.image_flip = False
    ld2 = PretrainLoader(c2, c2.data.dataset_dir)
    flips = 0
    for seed in range(6):
        def draw(purpose, seed=seed):
            return np.random.default_rng([seed, purpose])

        sc = ld._scan(entry, 0, frame, 0, cams, None, draw)
        point_ids, pix_ids = sc["sp"], sc["pix_ids"]
        # recompute the unflipped assignment with the same draws: the ids must agree
        sc2 = ld2._scan(ld2.sources[0], 0, frame, 0, cams, None, draw)
        ids2, pix2 = sc2["sp"], sc2["pix_ids"]
        np.testing.assert_array_equal(point_ids, ids2)  # same superpoints, flipped or not
        flips += not np.array_equal(pix_ids, pix2)
        if not np.array_equal(pix_ids, pix2):
            np.testing.assert_array_equal(pix_ids[0], pix2[0][:, ::-1])
    assert flips > 0


def test_resized_intrinsics_keep_pixels_on_the_same_surface(tiny_prepared):
    c, root = tiny_prepared
    from largead_jax.prepared.cache import PreparedSource

    src = PreparedSource(root, "train", "synthetic:nuscenes_like")
    f = src[0]
    cam = f.cameras[0]
    img, sem, K = resize_camera(cam.image, cam.semantic, cam.K, (90, 160))
    idx, pix, _, _ = project_points(f.points, K, cam.T_cam_lidar, (90, 160))
    assert (f.labels[idx] == sem[pix[:, 0], pix[:, 1]]).mean() > 0.8


def test_killed_and_resumed_run_ends_like_an_uninterrupted_one(tiny_prepared, tmp_path):
    c = _cfg(tiny_prepared, steps=4)
    full, _ = pretrain(c, tmp_path / "a", progress=False)
    # the uninterrupted run logs every step's terms and keeps its last two checkpoints
    lines = [json.loads(ln) for ln in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [1, 2, 3, 4]
    assert all(np.isfinite(r["loss_vfm"]) and r["dropped_superpixels"] == 0 for r in lines)
    assert all(np.isfinite(r["loss_tmp"]) and r["loss_tmp"] > 0 and r["loss_p2s"] > 0 for r in lines)
    assert int(full.step) == 4 and sorted(p.name for p in (tmp_path / "a" / "checkpoints").iterdir()) == ["2", "4"]
    pretrain(c, tmp_path / "b", progress=False, stop_after=3)  # "killed" after step 3, checkpoint at 2
    with open(tmp_path / "b" / "metrics.jsonl", "a") as f:  # and killed mid-write of step 4's line
        f.write('{"step": 4, "loss": 1')
    resumed, _ = pretrain(c, tmp_path / "b", progress=False)
    for x, y in zip(jax.tree_util.tree_leaves(full), jax.tree_util.tree_leaves(resumed)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    steps = [json.loads(ln)["step"] for ln in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]  # the re-done step 3 is logged once, the cut line dropped


def test_a_damaged_metrics_line_before_the_last_is_named(tmp_path):
    from largead_jax.train.metric_log import MetricsFileError, read_metrics

    p = tmp_path / "metrics.jsonl"
    p.write_text('{"step": 1, "loss": 2.0}\n{"step": 2, "lo\n{"step": 3, "loss": 1.0}\n')
    with pytest.raises(MetricsFileError, match=r"metrics\.jsonl: line 2 is not a metrics record"):
        read_metrics(p)
    p.write_text('{"step": 1, "loss": 2.0}\n[1, 2]')
    assert read_metrics(p) == [{"step": 1, "loss": 2.0}]


def test_superpixel_capacity_overflow_is_counted(tiny_prepared):
    c = _cfg(tiny_prepared, max_superpixels_per_image=4)
    b, stats = PretrainLoader(c, c.data.dataset_dir).batch(0)
    assert stats["dropped_superpixels"] > 0
    assert b.pixel_sp.max() < 2 * 4


def test_unknown_feature_is_refused(tiny_prepared):
    c = _cfg(tiny_prepared)
    c.model.in_features = ("elongation",)
    with pytest.raises(ValueError, match="elongation"):
        PretrainLoader(c, c.data.dataset_dir)


def test_main_job_end_to_end_writes_its_outputs(tiny_prepared, tmp_path):
    from largead_jax.main import run

    c = _cfg(tiny_prepared, steps=2, term_grad_norms=True)
    c.probe.update(steps=50)
    c.probe.source = "nusc"
    out = run(c, tmp_path)
    ev = json.loads((tmp_path / "eval.json").read_text())
    assert 0.0 <= ev["pretrained"]["miou"] <= 1.0 and 0.0 <= ev["random_init"]["miou"] <= 1.0
    assert "road" in ev["per_class_iou"] and ev["pretrained"]["val_points"] > 1000
    assert (tmp_path / "metrics.jsonl").exists() and (tmp_path / "data_report.json").exists()
    # prepare's stages, timed per item in the done / temporal records, summed in the report
    stages = json.loads((tmp_path / "data_report.json").read_text())["synthetic:nuscenes_like"]["prepare_seconds"]
    want = {"read", "superpixels.slic", "superpixels.sam", "superpixels.seem", "resize", "statistics", "write"}
    assert set(stages["train"]) == want | {"temporal_segments"} and set(stages["val"]) == want
    assert all(v["total"] > 0 and v["items"] == 3 for v in stages["val"].values())
    assert any(p.name.endswith("_bev_labels.png") for p in (tmp_path / "pictures").iterdir())
    assert any(p.name.endswith("_bev_boxes.png") for p in (tmp_path / "pictures").iterdir())
    assert out["pretrain"]["step"] == 2
    import cv2

    curves = cv2.imread(str(tmp_path / "pictures" / "loss_curves.png"))  # drawn from metrics.jsonl
    assert curves is not None and curves.shape[0] > 900 and curves.std() > 10  # three panels: the term norms too


def test_loader_yields_temporal_pairs_with_shared_ids(tiny_prepared):
    from largead_jax.prepared.cache import PreparedSource

    c = _cfg(tiny_prepared, max_points_per_scan=0)
    c.model.buckets = (65536,)  # whole scans (the loader only, nothing is compiled)
    ld = PretrainLoader(c, c.data.dataset_dir)
    b, _ = ld.batch(1)
    pb, t0, t1 = b.sparse.point_batch[0], b.point_tmp0[0], b.point_tmp1[0]
    assert (t0[pb != 0] == -1).all() and (t1[pb != 1] == -1).all()   # frame t in slot 0, t+n in slot 1
    src = PreparedSource(c.data.dataset_dir, "train", c.data.sources.nusc.name)
    # the anchor is whichever cached item has exactly these ids (uncropped scans keep point order)
    found = [i for i in src.temporal_anchors()
             if np.array_equal(src.temporal(i)[0], t0[pb == 0]) and np.array_equal(src.temporal(i)[2], t1[pb == 1])]
    assert len(found) == 1
    assert set(t0[t0 >= 0]) & set(t1[t1 >= 0])


def test_loader_refuses_odd_pairs(tiny_prepared):
    c = _cfg(tiny_prepared, batch_size=3)
    with pytest.raises(ValueError, match="even"):
        PretrainLoader(c, c.data.dataset_dir)


def test_cross_source_term_pools_per_source_and_class():
    """L_cdp wiring against a numpy pooling: rows = (source, VFM class) means of the point
    embeddings, averaged over the source pairs that share a class."""
    import jax.numpy as jnp

    from largead_jax import losses
    from largead_jax.sparse.batch import SparseInput
    from largead_jax.train.batch import Batch
    from largead_jax.train.objective import cross_source_term

    rng = np.random.default_rng(0)
    P, D, S, C = 300, 8, 3, 5
    emb = rng.normal(size=(P, D)).astype(np.float32)
    pbatch, cls = rng.integers(-1, 4, P).astype(np.int32), rng.integers(-1, C, P).astype(np.int32)
    cls[(pbatch == 3) & (cls == 4)] = 0  # class 4 absent in source 1
    source = np.array([2, 0, 2, 1], np.int32)
    sp = SparseInput(None, pbatch >= 0, pbatch, (), (), ())
    batch = Batch(None, sp, point_cls=cls, source=source)
    got = float(cross_source_term(jnp.asarray(emb), batch, S, C, 0.07))
    pooled, valid = np.zeros((S, C, D), np.float32), np.zeros((S, C), bool)
    for s in range(S):
        for k in range(C):
            sel = (pbatch >= 0) & (cls == k) & (source[np.clip(pbatch, 0, None)] == s)
            if sel.any():
                pooled[s, k], valid[s, k] = emb[sel].mean(0), True
    vals = [float(losses.cross_source_loss(pooled[m], pooled[n], valid[m], valid[n], 0.07))
            for m in range(S) for n in range(m + 1, S) if (valid[m] & valid[n]).any()]
    assert len(vals) == 3 and not valid[1, 4]
    np.testing.assert_allclose(got, np.mean(vals), rtol=1e-5)
    one = batch.replace(source=np.zeros(4, np.int32))  # a single source in the shard: no pair, zero
    assert float(cross_source_term(jnp.asarray(emb), one, S, C, 0.07)) == 0.0


def test_temporal_terms_vanish_for_identical_frames():
    """A pair whose two frames are the same scan, with well-separated segment features: L_tmp and
    L_p2s are near their minimum, and L_p2s is the mean of the two single-frame values (Eq. 5
    classifies a point among the prototypes of its own frame; over both frames' prototypes the
    same object would be a negative and the loss would sit at log 2)."""
    import jax.numpy as jnp

    from largead_jax import losses
    from largead_jax.train.batch import Batch
    from largead_jax.train.objective import Objective, loss_terms

    K, per_seg, T, tau = 6, 5, 8, 0.07
    seg = np.repeat(np.arange(K), per_seg)                      # one frame: K segments
    emb = np.eye(16, dtype=np.float32)[seg]                     # segment i's points all = e_i
    n = len(seg)
    feats = np.concatenate([emb, emb])                          # frame t, then the same scan at t+1
    t0 = np.concatenate([seg, np.full(n, -1)]).astype(np.int32)
    t1 = np.concatenate([np.full(n, -1), seg]).astype(np.int32)
    batch = Batch(None, None, point_tmp0=t0, point_tmp1=t1, tmp_sample=np.arange(2 * n, dtype=np.int32))
    objective = Objective(("tmp", "p2s"), tau, 1, T, 1, 0)
    terms = loss_terms(jnp.asarray(feats), jnp.zeros((1, 1, 1, 16)), batch, objective)
    floor = np.log1p((K - 1) * np.exp(-1 / tau))                # InfoNCE with one positive at cos 1, rest 0
    assert float(terms["p2s"]) < 2 * floor + 1e-5 and floor < 1e-5
    assert float(terms["tmp"]) < 4 * floor + 1e-5
    single = [float(losses.point_to_segment_loss(jnp.asarray(feats), jnp.asarray(t), T, tau)) for t in (t0, t1)]
    np.testing.assert_allclose(float(terms["p2s"]), np.mean(single), rtol=1e-6, atol=1e-9)
    both = np.where(t0 >= 0, t0, np.where(t1 >= 0, t1 + T, -1))  # the wrong wiring: 2T prototypes
    wrong = float(losses.point_to_segment_loss(jnp.asarray(feats), jnp.asarray(both), 2 * T, tau))
    assert abs(wrong - np.log(2)) < 1e-3


# The loss curve of a tiny run: it guards against silent numeric changes. Every setting it depends
# on is spelled out, so later changes of defaults do not move it. It must be a function of the
# seed and the pinned versions (constraints.txt) alone, so it was measured across the factors
# that differ between machines, on one machine: native vs pure-XLA sparse conv, XLA's ISA capped
# at AVX and at SSE4.2 (--xla_cpu_max_isa), one thread vs two (taskset, intra-op threads 1),
# numpy's SIMD dispatch off (NPY_DISABLE_CPU_FEATURES=X86_V3) and OpenBLAS's Sandybridge and
# Nehalem kernels (this curve and the one before the loader's keyed streams: the worse of the two
# below). Largest relative deviation, steps 1 / 2 / 3 / 4: losses 2e-7 / 2e-7 / 1.7e-6 / 1.6e-5,
# grad_norm 1.5e-7 / 1.6e-6 / 7.1e-5 / 1.1e-3 (Adam's first updates are g / |g| per weight, so
# last-bit differences of tiny gradients become lr-sized steps, and they grow with each step).
# Tolerances: about 4x those. A discrete change of the prepared data is far larger: the temporal
# segments' old CPU-dependent tie order (prepared/temporal_segments.py) moved step 1's loss by 1.7e-4.
PINNED_CURVE = [
    {"step": 1, "loss": 19.140587, "loss_vfm": 5.455029, "loss_tmp": 8.9877224, "loss_p2s": 4.6978359, "grad_norm": 12.528241},
    {"step": 2, "loss": 18.47121, "loss_vfm": 5.4125862, "loss_tmp": 8.6424923, "loss_p2s": 4.416132, "grad_norm": 9.7190542},
    {"step": 3, "loss": 17.604328, "loss_vfm": 5.2865605, "loss_tmp": 8.256815, "loss_p2s": 4.0609522, "grad_norm": 10.065668},
    {"step": 4, "loss": 17.653605, "loss_vfm": 5.2091489, "loss_tmp": 8.3004189, "loss_p2s": 4.1440368, "grad_norm": 6.5560431},
]
PINNED_RTOL = {1: (1e-6, 1e-6), 2: (1e-6, 1e-5), 3: (1e-5, 3e-4), 4: (7e-5, 5e-3)}  # step: (losses, grad_norm)


def test_pinned_loss_curve_of_a_tiny_run(tiny_prepared, tmp_path):
    """The pinned curve, and each logged step's grad_norm/<term>: at step 1 the norm over the
    backbone's parameters (not the heads) of the gradient of weight * term at the initial
    parameters, recomputed here with jax.grad of one shard's loss, outside the mesh and the
    weight masking of train/step.py."""
    import jax.numpy as jnp
    import optax

    from largead_jax.models.teachers import build_teacher
    from largead_jax.train.batch import shard
    from largead_jax.train.step import StepSpec, init_state, shard_loss

    c = _cfg(tiny_prepared, steps=4, lr=1e-3, checkpoint_every=4, superpixel_kind="slic", id_mode="per_image",
             max_points_per_scan=3000, image_hw=(48, 80), cameras_per_scan=1, temperature=0.07, weight_decay=1e-4,
             warmup_frac=0.1, clip_norm=1.0, max_superpixels_per_image=256, max_temporal_segments=256,
             temporal_points_per_scan=2048, misalignment_percent=0.0, mixing="mixed", term_grad_norms=True)
    c.pretrain.augment.update(rotate=True, flip=True, scale=(0.95, 1.05), image_flip=True)
    c.teacher.update(name="efficientnet_lite0", weights="default", endpoint="stage5")
    c.model.update(arch="minkunet18", width=0.125, embed_dim=64, buckets=(16384,))
    c.loss.cdp.enabled = False
    pretrain(c, tmp_path, progress=False)
    got = [json.loads(ln) for ln in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in got] == [r["step"] for r in PINNED_CURVE]
    for g, want in zip(got, PINNED_CURVE):
        for k in ("loss", "loss_vfm", "loss_tmp", "loss_p2s", "grad_norm"):
            rtol = PINNED_RTOL[g["step"]][k == "grad_norm"]
            np.testing.assert_allclose(g[k], want[k], rtol=rtol, err_msg=f"step {g['step']} {k}")
        assert {k for k in g if k.startswith("grad_norm/")} == {"grad_norm/vfm", "grad_norm/tmp", "grad_norm/p2s"}
    teacher, tv, _, _ = build_teacher(c.teacher.name, c.teacher.weights, c.teacher.endpoint, seed=int(c.seed))
    spec = StepSpec.from_config(c, teacher)
    full = PretrainLoader(c, c.data.dataset_dir).batch(0)[0]  # one shard on the leading axis
    state = init_state(shard(full, 0), tv, int(c.seed), spec=spec)

    @jax.jit
    def grad_of(weights):  # batch norm synchronises over "data": a vmap of one shard names it
        f = lambda bb: jax.grad(lambda p: shard_loss(p, state.batch_stats, bb, tv, weights, spec)[0])(  # noqa: E731
            state.params)
        return jax.tree_util.tree_map(lambda a: a[0], jax.vmap(f, axis_name="data")(full))

    for term in ("vfm", "tmp", "p2s"):
        g = grad_of({t: jnp.float32(t == term) for t in ("vfm", "tmp", "p2s")})
        want = float(optax.tree.norm({k: v for k, v in g.items() if k not in ("point_head", "image_head")}))
        np.testing.assert_allclose(got[0][f"grad_norm/{term}"], want, rtol=2e-4, err_msg=term)


def test_loader_worker_processes_deliver_the_same_batches_in_order(tiny_prepared):
    c = _cfg(tiny_prepared)
    ld = PretrainLoader(c, c.data.dataset_dir)
    got = list(ld.prefetch(2, 6, depth=1, workers=2))
    assert [s for s, _, _ in got] == [2, 3, 4, 5]
    for s, b, stats in got:
        want, want_stats = ld.batch(s)
        assert stats == want_stats
        for x, y in zip(jax.tree_util.tree_leaves(b), jax.tree_util.tree_leaves(want)):
            np.testing.assert_array_equal(x, y)

