"""Progress bars off a terminal, the metric log's TensorBoard events, the train state."""
import io
import struct

import numpy as np
import pytest

from largead_jax.common import timing
from largead_jax.common.progress import LineProgress
from largead_jax.train.metric_log import MetricLog, read_metrics


def test_line_progress_writes_whole_lines_at_most_every_interval():
    out = io.StringIO()
    bar = LineProgress(total=5, desc="pretrain", unit="step", interval=3600, stream=out)
    for k in range(5):
        bar.set_postfix(loss=f"{k:.1f}")
        bar.update()
    bar.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    # the first update, then nothing within the hour, then the last (at the total); close adds none
    assert len(lines) == 2 and lines[0].startswith("pretrain: 1/5 step (20%)") and "loss=0.0" in lines[0]
    assert lines[1].startswith("pretrain: 5/5 step (100%)") and lines[1].endswith("loss=4.0")
    every = io.StringIO()
    bar = LineProgress(total=None, desc="x", interval=0.0, stream=every)
    for _ in range(3):
        bar.update()
    bar.close()
    assert [ln.split(",")[0] for ln in every.getvalue().splitlines()] == ["x: 1 it", "x: 2 it", "x: 3 it"]


def _events(path):
    """The (tag, step, value) scalars of a TensorBoard event file, parsed from its TFRecord framing
    (u64 length, u32 crc, payload, u32 crc) with the Event protobuf tensorboardX ships."""
    from tensorboardX.proto import event_pb2

    data, pos, out = path.read_bytes(), 0, []
    while pos < len(data):
        (n,) = struct.unpack("<Q", data[pos:pos + 8])
        ev = event_pb2.Event.FromString(data[pos + 12:pos + 12 + n])
        pos += 12 + n + 4
        for v in ev.summary.value:
            out.append((v.tag, ev.step, v.simple_value))
    return out


def test_metric_log_writes_jsonl_and_tensorboard_scalars(tmp_path):
    pytest.importorskip("tensorboardX")  # a test extra; the optional 'tensorboard' extra for users
    with MetricLog(tmp_path / "metrics.jsonl", tmp_path / "tb") as log:
        log.write({"step": 1, "loss": 2.5, "loss_vfm": 1.5, "sources": ["a"]})
        log.write({"step": 2, "loss": 2.0, "loss_vfm": 1.25, "ok": True})
    assert read_metrics(tmp_path / "metrics.jsonl")[1] == {"step": 2, "loss": 2.0, "loss_vfm": 1.25, "ok": True}
    (ev,) = list((tmp_path / "tb").glob("events.out.tfevents.*"))
    scalars = _events(ev)
    assert sorted(scalars) == [("loss", 1, 2.5), ("loss", 2, 2.0), ("loss_vfm", 1, 1.5), ("loss_vfm", 2, 1.25)]


def test_median_ms_times_only_the_calls_after_warm_up(monkeypatch):
    clock = iter([0.0, 0.5, 1.0, 1.1, 2.0, 2.3])   # the three timed calls last 0.5, 0.1, 0.3 s
    monkeypatch.setattr(timing.time, "perf_counter", lambda: next(clock))
    calls = []
    assert timing.median_ms(lambda: calls.append(1), reps=3, warmup=2) == pytest.approx(300.0)
    assert len(calls) == 5
    with pytest.raises(ValueError, match="reps"):
        timing.median_ms(lambda: None, reps=0)


def test_every_expected_failure_is_one_error_line(capsys):
    # one hierarchy: the command prints any ExpectedError (and an OSError naming its file) as one
    # line and exits 1; anything else keeps its traceback. The two checkpoint errors are two names
    from largead_jax.common.errors import ExpectedError
    from largead_jax.common.lock import WorkdirBusy
    from largead_jax.config_check import ConfigError
    from largead_jax.main import reported_errors
    from largead_jax.models.torch_checkpoint import TorchCheckpointError
    from largead_jax.prepared.cache import CacheError
    from largead_jax.prepared.source_check import SourceError
    from largead_jax.sparse.kernel_map import CapacityError
    from largead_jax.sparse.native import NativeBuildError
    from largead_jax.superpixels.vfm_files import VFMFileError
    from largead_jax.train.checkpoint import CheckpointError
    from largead_jax.common.errors import NonFiniteLoss
    from largead_jax.train.metric_log import MetricsFileError

    kinds = (ConfigError, CacheError, SourceError, VFMFileError, CapacityError, CheckpointError, TorchCheckpointError,
             WorkdirBusy, NonFiniteLoss, NativeBuildError, MetricsFileError)
    assert CheckpointError is not TorchCheckpointError
    for k in kinds:
        assert issubclass(k, ExpectedError)
        with pytest.raises(SystemExit) as e, reported_errors():
            raise k("the file at fault and the way out")
        assert e.value.code == 1
        assert capsys.readouterr().err == f"error: {k.__name__}: the file at fault and the way out\n"
    with pytest.raises(KeyError), reported_errors():     # a bug is not an expected failure
        raise KeyError("x")


def test_train_state_updates_like_optax_and_reads_checkpoints_of_the_old_dict_state(tmp_path):
    import jax.numpy as jnp
    import optax

    from largead_jax.train.checkpoint import Checkpointer
    from largead_jax.train.state import TrainState, gradient_step

    tx = optax.sgd(0.5)
    s = TrainState.create({"backbone": {"w": jnp.array([1.0, -2.0])}}, {"backbone": {"m": jnp.zeros(1)}}, tx)
    # loss = sum(w^2): gradient 2w, so one SGD step at 0.5 takes w to 0; batch stats are replaced
    s2, loss = gradient_step(s, lambda p: ((p["backbone"]["w"] ** 2).sum(), {"backbone": {"m": jnp.ones(1)}}), tx)
    assert float(loss) == 5.0 and int(s2.step) == 1
    np.testing.assert_allclose(np.asarray(s2.params["backbone"]["w"]), [0.0, 0.0])
    assert float(s2.backbone[1]["m"][0]) == 1.0 and set(s2.variables) == {"params", "batch_stats"}
    # a checkpoint written when the state was a dict of the same four keys restores into the dataclass
    old = {"params": {"backbone": {"w": jnp.array([3.0, 4.0])}}, "batch_stats": {"backbone": {"m": jnp.full(1, 7.0)}},
           "opt_state": s.opt_state, "step": jnp.array(9, jnp.int32)}
    with Checkpointer(tmp_path / "ck", 1, 1) as ck:
        ck.save(9, old, {"step": 9}, force=True)
        back, meta = ck.restore(s)
    assert isinstance(back, TrainState) and int(back.step) == 9 and meta["step"] == 9
    np.testing.assert_allclose(np.asarray(back.params["backbone"]["w"]), [3.0, 4.0])


def test_job_results_are_written_whole_with_numpy_values_as_plain_numbers(tmp_path):
    import json

    from largead_jax.common.files import write_result

    out = write_result(tmp_path / "job", {"miou": np.float32(0.5), "per_class": np.array([0.25, 1.0]), "n": np.int64(3)})
    assert out == tmp_path / "job" / "eval.json"
    assert json.loads(out.read_text()) == {"miou": 0.5, "per_class": [0.25, 1.0], "n": 3}
    with pytest.raises(TypeError, match="set in a result"):
        write_result(tmp_path / "job", {"bad": {1, 2}})
    # the failed write left the previous file whole and no temporary file behind
    assert json.loads(out.read_text())["n"] == 3 and [p.name for p in (tmp_path / "job").iterdir()] == ["eval.json"]
