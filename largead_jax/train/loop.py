"""Image-to-LiDAR pretraining (Eq. 12): the loop around the jitted step.

`pretrain(config, workdir)` trains from the prepared data under WORKDIR/data, writes
WORKDIR/checkpoints (orbax), WORKDIR/metrics.jsonl (and TensorBoard events under
WORKDIR/tensorboard when tensorboardX is installed), and resumes from the latest checkpoint
when one exists: batches are a function of (seed, step), so a resumed run ends with the same
parameters as an uninterrupted one.
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

import math

import jax

from ..common.errors import NonFiniteLoss  # noqa: F401 - raised here, imported from here by callers
from ..common.fingerprint import fingerprint, flatten
from ..common.lock import hold, hold_data
from ..common.progress import progress as progress_bar
from ..models.teachers import build_teacher
from ..prepared.prepare import dataset_dir
from .batch import shard
from .checkpoint import Checkpointer
from .distributed import global_batch, replicate
from .loader import PretrainLoader
from .metric_log import MetricLog, read_metrics
from .objective import loss_weights
from .step import StepSpec, init_state, term_gradient_norms, train_step

log = logging.getLogger(__name__)

# what a pretraining state does not depend on: the jobs after it, bookkeeping, parallelism
_NOT_STATE = ("job", "downstream", "finetune", "robustness", "probe", "distributed", "restart", "data.prepare_workers",
              "data.dataset_dir", "pretrain.log_every", "pretrain.checkpoint_every", "pretrain.keep_checkpoints",
              "pretrain.prefetch", "pretrain.num_devices", "pretrain.loader_workers", "pretrain.term_grad_norms",
              "model.probe_buckets")


def state_config(config) -> dict:
    """The flattened config a pretraining state depends on (its checkpoints' fingerprint)."""
    return {k: v for k, v in flatten(config).items() if not any(k == x or k.startswith(x + ".") for x in _NOT_STATE)}


def pretrain(config, workdir, progress: bool = True, stop_after: int | None = None):
    """Train config.pretrain.steps steps (resuming); returns (state, last metrics).

    stop_after: stop (as if killed) after that many steps of this call — for resume tests.
    """
    with hold(workdir, process_tag()), hold_data(dataset_dir(config, workdir)):
        return _pretrain(config, Path(workdir), progress, stop_after)


def process_tag() -> str:
    """'' in a single-process job, else this process's index (each process of a multi-process job
    locks the shared workdir under its own name)."""
    return f".process{jax.process_index()}" if jax.process_count() > 1 else ""


def _pretrain(config, workdir: Path, progress: bool, stop_after: int | None):
    pc, tc = config.pretrain, config.teacher
    loader = PretrainLoader(config, dataset_dir(config, workdir))
    teacher, teacher_vars, _, _ = build_teacher(tc.name, tc.weights, tc.endpoint, seed=int(config.seed))
    spec = StepSpec.from_config(config, teacher)
    teacher_vars = replicate(teacher_vars, spec.mesh)
    weights = replicate(loss_weights(config, spec.objective), spec.mesh)
    first, _ = loader.batch(0)
    state = replicate(init_state(shard(first, 0), teacher_vars, int(config.seed), spec=spec), spec.mesh)
    metrics_path = workdir / "metrics.jsonl"
    parts = {**state_config(config), **{f"data_digest.{s.key}": s.data.digest() for s in loader.sources}}
    with Checkpointer(workdir / "checkpoints", pc.checkpoint_every, pc.keep_checkpoints) as ckpt:
        state, meta, start = ckpt.resume(state, metrics_path, parts, bool(config.restart),
                                         owns_metrics=jax.process_index() == 0)
        if meta is not None:
            state = replicate(state, spec.mesh)
            log.info("resuming from step %d", start)
        total = int(pc.steps)
        end = total if stop_after is None else min(total, start + int(stop_after))
        logged = read_metrics(metrics_path)
        last = logged[-1] if logged and start >= end else {}  # nothing left to run: the last logged step
        bar = progress_bar(total=total, initial=start, desc="pretrain", unit="step",
                           enabled=progress and jax.process_index() == 0)
        t_prev, wait = time.perf_counter(), 0.0
        with MetricLog(metrics_path, workdir / "tensorboard", enabled=jax.process_index() == 0) as mlog:
            it = loader.prefetch(start, end, int(pc.prefetch), int(pc.loader_workers))
            while True:
                t_w = time.perf_counter()
                try:
                    step, batch, stats = next(it)
                except StopIteration:
                    break
                wait += time.perf_counter() - t_w
                done = step + 1
                logs = done % int(pc.log_every) == 0 or done == end
                gb = global_batch(batch, spec.mesh)
                # before the step: train_step donates the state
                norms = term_gradient_norms(state, gb, teacher_vars, weights, spec) if logs and pc.term_grad_norms else {}
                state, m = train_step(state, gb, teacher_vars, weights, spec=spec)
                loss = float(m["loss"])  # checked every step, before anything of it is saved
                if not math.isfinite(loss):
                    terms = {k: float(v) for k, v in m.items() if k.startswith("loss_")}
                    raise NonFiniteLoss(f"pretraining step {done}: loss {loss} ({terms}); stopped, nothing of this step "
                                        f"was saved (lower pretrain.lr, or check the data)")
                if logs:
                    m = {k: float(v) for k, v in jax.device_get(m).items()}
                    m.update({f"grad_norm/{k}": v for k, v in norms.items()})
                    now = time.perf_counter()
                    n_steps = done - last.get("step", start)
                    rec = {"step": done, **m, "steps_per_s": n_steps / (now - t_prev),
                           "scans_per_s": n_steps * int(pc.batch_size) / (now - t_prev),
                           "loader_wait_s": wait / max(n_steps, 1), **{k: v for k, v in stats.items() if k != "sources"}}
                    mlog.write(rec)
                    t_prev, wait, last = now, 0.0, rec
                    bar.set_postfix(loss=f"{m['loss']:.3f}", scans_s=f"{rec['scans_per_s']:.2f}")
                bar.update()
                if done % int(pc.checkpoint_every) == 0 or done == total:
                    ckpt.save(done, state, {"step": done, "seed": int(config.seed), "fingerprint": fingerprint(parts),
                                            "config": parts}, force=True)
        bar.close()
    return state, last
