"""Downstream jobs: label fractions, fine-tuning (resumable), linear probing, the robustness
benchmark and the prediction picture."""
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from largead_jax.prepared.cache import PreparedSource
from largead_jax.downstream.label_fraction import fraction_subset
from largead_jax.viz.prediction import ERROR, prediction_colours


def test_fraction_subsets_by_scene_and_by_scan():
    items = [f"scene-{s:04d}_{i:06d}" for s in range(12) for i in range(3)]
    idx, rec = fraction_subset(items, 25, "scenes")          # k = 4: scenes 0, 4, 8
    assert rec["k"] == 4 and rec["scenes_kept"] == ["scene-0000", "scene-0004", "scene-0008"]
    assert idx == [0, 1, 2, 12, 13, 14, 24, 25, 26] and rec["frames"] == 9
    idx, rec = fraction_subset(items, 10, "scans")           # k = 10: scans 0, 10, 20, 30
    assert idx == [0, 10, 20, 30] and rec["k"] == 10
    assert fraction_subset(items, 1, "scenes")[1]["scenes_kept"] == ["scene-0000"]   # k = 100
    assert fraction_subset(items, 5, "scans")[1]["k"] == 20
    assert len(fraction_subset(items, 100, "scenes")[0]) == 36
    # fractions that are not 1/k are taken as asked, not rounded to 1/k (75% was 100%, 40% was 50%)
    for pct, n_scenes in ((75, 9), (40, 5), (30, 4)):  # round(12 * pct / 100) of the 12 scenes
        idx, rec = fraction_subset(items, pct, "scenes")
        assert len(rec["scenes_kept"]) == n_scenes and rec["k"] is None and len(idx) == 3 * n_scenes
        assert rec["percent_taken"] == pytest.approx(100 * n_scenes / 12)
    idx, rec = fraction_subset(items, 75, "scans")
    assert len(idx) == 27 and idx[:4] == [0, 1, 2, 4] and rec["percent_taken"] == 75.0
    with pytest.raises(ValueError, match="fraction"):
        fraction_subset(items, 0, "scenes")
    with pytest.raises(ValueError, match="mode"):
        fraction_subset(items, 10, "frames")


def test_prediction_colours_mark_errors_red():
    pal = np.array([[0, 0, 0], [10, 10, 10], [20, 20, 20]], np.uint8)
    col = prediction_colours(np.array([1, 2, 1, 2]), np.array([1, 1, 0, 2]), pal)
    np.testing.assert_array_equal(col, [[10, 10, 10], ERROR, [90, 90, 90], [20, 20, 20]])


def _job(tiny_prepared, job, **down):
    c, root = tiny_prepared
    c = c.copy_and_resolve_references()
    c.job = job
    c.probe.update(steps=50, source="nusc")
    c.downstream.update(**down)
    c.finetune.update(steps=4, max_points_per_scan=3000, log_every=1, checkpoint_every=2)
    c.pretrain.steps = 2
    return c


def test_finetune_resumes_exactly(tiny_prepared, tmp_path):
    from largead_jax.downstream.finetune import finetune
    from largead_jax.downstream.spec import DownstreamSpec

    c = _job(tiny_prepared, "finetune")
    spec = DownstreamSpec.of(c, c.data.dataset_dir)
    src = PreparedSource(c.data.dataset_dir, "train", c.data.sources.nusc.name)
    args = (spec, src, [0, 1], src.stats(), None, 12)
    _, full = finetune(*args, tmp_path / "a", "m", progress=False)
    finetune(*args, tmp_path / "b", "m", progress=False, stop_after=3)   # killed after 3, checkpoint at 2
    _, resumed = finetune(*args, tmp_path / "b", "m", progress=False)
    for x, y in zip(jax.tree_util.tree_leaves(full), jax.tree_util.tree_leaves(resumed)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    lines = [json.loads(s) for s in (tmp_path / "b" / "finetune" / "m" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [1, 2, 3, 4] and all(np.isfinite(r["loss"]) for r in lines)
    # a stop request (a sitting's deadline) between checkpoints: the loop saves the step it is at
    # (1, off the every-2 schedule) and raises; the resumed run loses no step
    from largead_jax.train import stop_request

    stop_request.request_stop()
    try:
        with pytest.raises(stop_request.StopRequested, match="after step 1 of 4"):
            finetune(*args, tmp_path / "c", "m", progress=False)
    finally:
        stop_request.clear()
    assert sorted(p.name for p in (tmp_path / "c" / "finetune" / "m" / "checkpoints").iterdir()) == ["1"]
    _, stopped = finetune(*args, tmp_path / "c", "m", progress=False)
    for x, y in zip(jax.tree_util.tree_leaves(full), jax.tree_util.tree_leaves(stopped)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    # the same config on other data (here: two prepared items swapped): refused, not taken as done
    import shutil

    from largead_jax.train.checkpoint import CheckpointError

    other = Path(shutil.copytree(c.data.dataset_dir, tmp_path / "other_data"))
    done = other / Path(src.dir).relative_to(c.data.dataset_dir) / "done"
    a, b = (done / f"{src.items[i]}.json" for i in (0, 1))
    a_text = a.read_text()
    a.write_text(b.read_text())
    b.write_text(a_text)
    src2 = PreparedSource(other, "train", c.data.sources.nusc.name)
    assert src2.digest([0, 1]) != src.digest([0, 1]) and src2.digest([2]) == src.digest([2])
    with pytest.raises(CheckpointError, match="these keys differ:\n    data_digest: "):
        finetune(spec, src2, [0, 1], src.stats(), None, 12, tmp_path / "a", "m", progress=False)


@pytest.mark.parametrize("job", ["finetune", "linear_probe"])
def test_downstream_job_writes_eval_json_and_picture(tiny_prepared, tmp_path, job):
    from largead_jax.main import run

    c = _job(tiny_prepared, job, checkpoint="random", label_fraction=50.0, fraction_mode="scans")
    run(c, tmp_path)
    ev = json.loads((tmp_path / "eval.json").read_text())
    assert ev["job"] == job and list(ev["models"]) == ["random_init"]
    assert 0.0 <= ev["miou"] <= 1.0 and "road" in ev["per_class_iou"]
    assert ev["label_fraction"].pop("percent_taken") == pytest.approx(200 / 3)  # every 2nd of 3 scans
    assert ev["label_fraction"] == {"percent": 50.0, "k": 2, "mode": "scans", "frames": 2, "frames_total": 3}
    assert (tmp_path / "pictures" / "prediction_random_init.png").exists()


def test_missing_checkpoint_is_a_clear_error(tiny_prepared, tmp_path):
    from largead_jax.main import run

    from largead_jax.train.checkpoint import CheckpointError

    c = _job(tiny_prepared, "linear_probe", checkpoint=str(tmp_path / "nowhere"))
    with pytest.raises(CheckpointError, match="nowhere: no checkpoint folder"):
        run(c, tmp_path)


def test_robustness_job_pretrains_then_scores_both_backbones(tiny_prepared, tmp_path):
    from largead_jax.downstream.corruptions import CORRUPTIONS
    from largead_jax.main import run

    c = _job(tiny_prepared, "robustness")
    c.robustness.max_frames = 1
    run(c, tmp_path)
    r = json.loads((tmp_path / "robustness.json").read_text())
    assert set(r["models"]) == {"pretrained", "random_init"} and "random-init" in r["baseline"]
    assert r["val_frames"] == 1
    rnd = r["models"]["random_init"]
    assert rnd["mCE"] == pytest.approx(100.0)          # the baseline against itself
    for m in r["models"].values():
        assert set(m["miou"]) == set(CORRUPTIONS) and all(len(v) == 3 for v in m["miou_per_level"].values())
        assert m["mRR"] == pytest.approx(np.mean([np.mean(v) for v in m["miou_per_level"].values()]) / m["clean"] * 100)
    assert (tmp_path / "pictures" / "corruptions.png").exists() and (tmp_path / "checkpoints").exists()


def test_batch_norm_re_estimation_matches_the_scan_statistics(tiny_prepared):
    """Re-estimated on one scan until converged, the running statistics are that scan's batch
    statistics: the eval-mode backbone then computes what the train-mode one does."""
    import jax

    from largead_jax.downstream.features import apply_eval, backbone, random_backbone, reestimate_batch_stats, scan_batch
    from largead_jax.downstream.spec import DownstreamSpec
    from largead_jax.prepared.feature_stats import normalised_features

    c, root = tiny_prepared
    c = c.copy_and_resolve_references()
    c.probe.source = "nusc"
    spec = DownstreamSpec.of(c, root)
    params, stats = random_backbone(spec)
    _, new = reestimate_batch_stats(spec, params, stats, passes=120, max_frames=1)
    f = PreparedSource(root, "train", c.data.sources.nusc.name)[0]
    b = scan_batch(c.model, f.points, normalised_features(f, PreparedSource(root, "train", f.source).stats(),
                                                          tuple(c.model.in_features)))
    m = backbone(c.model)
    train_out, _ = m.apply({"params": params, "batch_stats": stats}, b.point_feats, b.sparse, train=True,
                           mutable=["batch_stats"])
    before = np.asarray(apply_eval({"params": params, "batch_stats": stats}, b.point_feats, b.sparse, model=m))
    after = np.asarray(apply_eval({"params": params, "batch_stats": new}, b.point_feats, b.sparse, model=m))
    err = lambda x: np.abs(x - np.asarray(train_out)).max() / np.abs(np.asarray(train_out)).max()  # noqa: E731
    assert err(after) < 1e-3 < err(before)
    assert all(np.abs(np.asarray(v)).max() > 0 for v in jax.tree_util.tree_leaves(new) if v.ndim)
