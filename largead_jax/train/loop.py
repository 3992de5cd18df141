"""Image-to-LiDAR pretraining (Eq. 12): the loop around the jitted step.

`pretrain(config, workdir)` trains from the prepared data under WORKDIR/data, writes
WORKDIR/checkpoints (orbax), WORKDIR/metrics.jsonl (and TensorBoard events under
WORKDIR/tensorboard when tensorboardX is installed), and resumes from the latest checkpoint
when one exists: batches are a function of (seed, step), so a resumed run ends with the same
parameters as an uninterrupted one.
"""
from __future__ import annotations

import logging
from pathlib import Path

import jax

from ..common.fingerprint import flatten
from ..common.lock import hold, hold_data
from ..models.teachers import build_teacher
from ..prepared.prepare import dataset_dir
from .batch import shard
from .distributed import global_batch, replicate
from .loader import PretrainLoader
from .objective import loss_weights
from .run_steps import LoopSpec, run_steps
from .step import StepSpec, init_state, term_gradient_norms, train_step

log = logging.getLogger(__name__)

# what a pretraining state does not depend on: the jobs after it, bookkeeping, parallelism
_NOT_STATE = ("job", "downstream", "finetune", "robustness", "probe", "distributed", "restart", "data.prepare_workers",
              "data.dataset_dir", "pretrain.log_every", "pretrain.checkpoint_every", "pretrain.keep_checkpoints",
              "pretrain.prefetch", "pretrain.num_devices", "pretrain.loader_workers", "pretrain.term_grad_norms",
              "model.probe_buckets", "model.maps")   # model.maps: where identical tables are built


def state_config(config) -> dict:
    """The flattened config a pretraining state depends on (its checkpoints' fingerprint)."""
    return {k: v for k, v in flatten(config).items() if not any(k == x or k.startswith(x + ".") for x in _NOT_STATE)}


def pretrain(config, workdir, progress: bool = True, stop_after: int | None = None):
    """Train config.pretrain.steps steps (resuming); returns (state, last metrics).

    stop_after: stop (as if killed) after that many steps of this call — for resume tests.
    """
    with hold(workdir, process_tag()), hold_data(dataset_dir(config.data, workdir)):
        return _pretrain(config, Path(workdir), progress, stop_after)


def process_tag() -> str:
    """'' in a single-process job, else this process's index (each process of a multi-process job
    locks the shared workdir under its own name)."""
    return f".process{jax.process_index()}" if jax.process_count() > 1 else ""


def _pretrain(config, workdir: Path, progress: bool, stop_after: int | None):
    pc, tc = config.pretrain, config.teacher
    loader = PretrainLoader(config, dataset_dir(config.data, workdir))
    teacher, teacher_vars, _, _ = build_teacher(tc.name, tc.weights, tc.endpoint, seed=int(config.seed))
    spec = StepSpec.from_config(config, teacher)
    teacher_vars = replicate(teacher_vars, spec.mesh)
    weights = replicate(loss_weights(config.loss, spec.objective), spec.mesh)
    first, _ = loader.batch(0)
    state = replicate(init_state(shard(first, 0), teacher_vars, int(config.seed), spec=spec), spec.mesh)
    parts = {**state_config(config), **{f"data_digest.{s.key}": s.data.digest() for s in loader.sources}}
    lead = jax.process_index() == 0
    loop = LoopSpec("pretraining", int(pc.steps), int(pc.log_every), int(pc.checkpoint_every),
                    int(pc.keep_checkpoints), bool(config.restart), "lower pretrain.lr, or check the data", lead,
                    int(pc.batch_size))

    def batches(start, end):
        for step, batch, stats in loader.prefetch(start, end, int(pc.prefetch), int(pc.loader_workers)):
            yield step, global_batch(batch, spec.mesh), {k: v for k, v in stats.items() if k != "sources"}

    def step_fn(state, gb, logs):
        # before the step: train_step donates the state
        norms = term_gradient_norms(state, gb, teacher_vars, weights, spec) if logs and pc.term_grad_norms else {}
        state, m = train_step(state, gb, teacher_vars, weights, spec=spec)
        return state, {**m, **{f"grad_norm/{k}": v for k, v in norms.items()}}

    def restored(state):
        log.info("resuming from step %d", int(state.step))
        return replicate(state, spec.mesh)

    return run_steps(state, workdir, loop, parts, batches, step_fn, {"seed": int(config.seed)}, restored,
                     progress, stop_after)
