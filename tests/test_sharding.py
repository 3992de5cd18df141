"""The compiled pretraining step across devices and shards (own file: its compiles are the
suite's longest, and pytest-xdist balances per file): one vs two devices, synchronised batch
norm, loss weights as an input."""
import jax
import numpy as np

from conftest import tiny_cfg as _cfg
from largead_jax.train.loader import PretrainLoader


def test_loss_weights_are_an_input_of_one_compiled_step(tiny_prepared):
    """Configs differing only in loss weights share one compiled step (a sweep compiles once), and
    the total is the weighted sum of the terms it reports."""
    from largead_jax.models.teachers import build_teacher
    from largead_jax.train.batch import shard
    from largead_jax.train.objective import loss_weights
    from largead_jax.train.step import StepSpec, init_state, train_step

    c = _cfg(tiny_prepared, steps=6, lr=3e-3)
    c2 = c.copy_and_resolve_references()
    c2.loss.tmp.weight, c2.loss.p2s.weight = 3.0, 0.5
    teacher, tv, _, _ = build_teacher(c.teacher.name, c.teacher.weights, c.teacher.endpoint)
    spec, spec2 = StepSpec.from_config(c, teacher), StepSpec.from_config(c2, teacher)
    assert spec == spec2 and hash(spec) == hash(spec2)
    batch, _ = PretrainLoader(c, c.data.dataset_dir).batch(0)
    out, sizes = {}, []
    for name, cfg in (("base", c), ("swept", c2)):
        state = init_state(shard(batch, 0), tv, 0, spec=spec)  # the step donates its state: a fresh one per call
        _, m = train_step(state, batch, tv, loss_weights(cfg.loss, spec.objective), spec=spec)
        out[name] = {k: float(v) for k, v in jax.device_get(m).items()}
        sizes.append(train_step._cache_size())
    assert sizes[0] == sizes[1]  # the second weight set compiled nothing
    for name, cfg in (("base", c), ("swept", c2)):
        m = out[name]
        expect = sum(float(cfg.loss[k].weight) * m[f"loss_{k}"] for k in ("vfm", "tmp", "p2s"))
        assert abs(m["loss"] - expect) < 1e-4 * max(1.0, abs(expect))
    assert abs(out["base"]["loss_tmp"] - out["swept"]["loss_tmp"]) < 1e-5  # same state, same batch
    assert abs(out["base"]["loss"] - out["swept"]["loss"]) > 0.1


def _step_parts(c, devices):
    from largead_jax.models.teachers import build_teacher
    from largead_jax.train.batch import shard
    from largead_jax.train.distributed import replicate
    from largead_jax.train.objective import loss_weights
    from largead_jax.train.step import StepSpec, init_state

    teacher, tv, _, _ = build_teacher(c.teacher.name, c.teacher.weights, c.teacher.endpoint)
    spec = StepSpec.from_config(c, teacher, devices=devices)
    tv = replicate(tv, spec.mesh)
    batch, _ = PretrainLoader(c, c.data.dataset_dir).batch(0)
    state = replicate(init_state(shard(batch, 0), tv, 0, spec=spec), spec.mesh)
    return spec, tv, replicate(loss_weights(c.loss, spec.objective), spec.mesh), batch, state


def test_two_device_step_equals_one_device_step(tiny_prepared):
    """The same global batch (2 shards) on a 1-device and a 2-device mesh gives the same step."""
    from largead_jax.train.step import batch_gradients

    assert len(jax.devices()) >= 2, "conftest sets --xla_force_host_platform_device_count=2"
    c = _cfg(tiny_prepared, num_shards=2, batch_size=4)  # one temporal pair per shard
    outs = []
    for devs in (jax.devices()[:1], jax.devices()[:2]):
        spec, tv, w, batch, state = _step_parts(c, devs)
        assert spec.mesh.size == len(devs)
        outs.append(jax.device_get(batch_gradients(state, batch, tv, w, spec=spec)))
    (g1, l1, s1), (g2, l2, s2) = outs
    np.testing.assert_allclose(l1, l2, rtol=1e-5)
    # gradients (what the optimizer consumes) and synchronised batch statistics agree; the
    # parameters after AdamW would amplify float noise in gradients that are zero in theory
    # (a conv weight feeding batch norm from a constant channel), so they are not compared
    for x, y in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g2)):
        x, y = np.asarray(x), np.asarray(y)  # summation order differs: compare at each leaf's scale
        np.testing.assert_allclose(x, y, rtol=1e-3, atol=1e-3 * max(np.abs(y).max(), 1e-12))
    for x, y in zip(jax.tree_util.tree_leaves(s1), jax.tree_util.tree_leaves(s2)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)


def test_synchronised_batchnorm_makes_shards_see_global_statistics(tiny_prepared):
    """Two shards of one temporal pair each give the batch statistics of one shard holding both
    pairs. (The two-shard config is the test above's: its program is compiled once.)"""
    from largead_jax.train.step import batch_gradients

    stats = []
    for shards in (1, 2):
        c = _cfg(tiny_prepared, num_shards=shards, batch_size=4)
        if shards == 1:
            c.model.buckets = (32768,)  # four sparse scans in one shard
        spec, tv, w, batch, state = _step_parts(c, jax.devices()[:1])
        stats.append(jax.device_get(batch_gradients(state, batch, tv, w, spec=spec))[2])
    # batch-norm running statistics depend only on the global batch's valid voxels
    for x, y in zip(jax.tree_util.tree_leaves(stats[0]), jax.tree_util.tree_leaves(stats[1])):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-5)
