"""The one resumable training loop of every job: pretraining, fine-tuning, detection, zero-shot
distillation.

`run_steps` restores the newest checkpoint of OUT/checkpoints whose fingerprint matches `parts`
(or refuses one of another config, or starts over with `restart`), runs the job's jitted step on
the batches of the steps left, stops at the first non-finite loss before anything of that step is
saved, logs to OUT/metrics.jsonl (and TensorBoard), and checkpoints every `checkpoint_every`
steps and at the last, and at the step a stop request (train/stop_request.py) arrives in, before
it raises StopRequested. Batches are a function of (seed, step), so a resumed run continues exactly
where it stopped.
"""
from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Callable, Iterator

import jax

from ..common.errors import NonFiniteLoss
from ..common.fingerprint import fingerprint
from ..common.progress import progress as progress_bar
from .checkpoint import Checkpointer
from .metric_log import MetricLog, read_metrics
from .stop_request import StopRequested, stop_requested


@dataclasses.dataclass(frozen=True)
class LoopSpec:
    what: str                   # "pretraining", "fine-tuning (name)": the progress bar's and errors' name
    steps: int
    log_every: int
    checkpoint_every: int
    keep_checkpoints: int = 1
    restart: bool = False
    nan_hint: str = "lower the learning rate, or check the data"
    lead: bool = True           # this process owns the metrics and draws the progress bar
    scans_per_step: int = 0     # > 0: scans per second logged too


def run_steps(state, out: Path, spec: LoopSpec, parts: dict, batches: Callable[[int, int], Iterator[tuple]],
              step_fn: Callable, meta: dict | None = None, restored: Callable = lambda s: s,
              progress: bool = True, stop_after: int | None = None):
    """Train from `state` (the initial state, also the template checkpoints restore into);
    returns (state, last logged record).

    batches(start, end): yields (step, batch, stats) in step order; stats (a dict) go to the log.
    step_fn(state, batch, logs) -> (state, metrics): one step; metrics hold "loss" (and may hold
      other scalars), `logs` says whether this step is logged (for extra diagnostics).
    meta: more fields for each checkpoint's record (the seed).
    restored(state): what to do with a restored state (place it on the devices).
    stop_after: stop (as if killed) after that many steps of this call — for resume tests.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    metrics_path = out / "metrics.jsonl"
    with Checkpointer(out / "checkpoints", spec.checkpoint_every, spec.keep_checkpoints) as ckpt:
        state, found, start = ckpt.resume(state, metrics_path, parts, spec.restart, owns_metrics=spec.lead)
        if found is not None:
            state = restored(state)
        total = int(spec.steps)
        end = total if stop_after is None else min(total, start + int(stop_after))
        logged = read_metrics(metrics_path)
        last = logged[-1] if logged and start >= end else {}  # nothing left to run: the last logged step
        bar = progress_bar(total=total, initial=start, desc=spec.what, unit="step", enabled=progress and spec.lead)
        t_prev, wait = time.perf_counter(), 0.0
        with MetricLog(metrics_path, out / "tensorboard", enabled=spec.lead) as mlog:
            it = iter(batches(start, end))
            while True:
                t_w = time.perf_counter()
                try:
                    step, batch, stats = next(it)
                except StopIteration:
                    break
                wait += time.perf_counter() - t_w
                done = step + 1
                logs = done % int(spec.log_every) == 0 or done == end
                state, m = step_fn(state, batch, logs)
                loss = float(m["loss"])  # checked every step, before anything of it is saved
                if not math.isfinite(loss):
                    terms = {k: float(v) for k, v in m.items() if k.startswith("loss_")}
                    raise NonFiniteLoss(f"{spec.what} step {done}: loss {loss}" + (f" ({terms})" if terms else "")
                                        + f"; stopped, nothing of this step was saved ({spec.nan_hint})")
                if logs:
                    m = {k: float(v) for k, v in jax.device_get(m).items()}
                    now = time.perf_counter()
                    n_steps = done - last.get("step", start)
                    rec = {"step": done, **m, "steps_per_s": n_steps / (now - t_prev),
                           "loader_wait_s": wait / max(n_steps, 1), **stats}
                    post = {"loss": f"{m['loss']:.3f}"}
                    if spec.scans_per_step:
                        rec["scans_per_s"] = rec["steps_per_s"] * spec.scans_per_step
                        post["scans_s"] = f"{rec['scans_per_s']:.2f}"
                    mlog.write(rec)
                    t_prev, wait, last = now, 0.0, rec
                    bar.set_postfix(**post)
                bar.update()
                stop = stop_requested() and done < end
                if done % int(spec.checkpoint_every) == 0 or done == total or stop:
                    ckpt.save(done, state, {"step": done, **(meta or {}), "fingerprint": fingerprint(parts),
                                            "config": parts}, force=True)
                if stop:
                    bar.close()
                    raise StopRequested(f"{spec.what} stopped on request after step {done} of {total}; "
                                        f"its checkpoint there ({out / 'checkpoints'}) resumes it", done)
        bar.close()
    return state, last
