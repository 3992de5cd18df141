"""The main job.

    python -m largead_jax.main --config configs/multisource.py --workdir DIR [--config.a.b=v]

Stages, each skipped when its output is already there (so a re-run resumes):
1. prepare: frames, superpixels and temporal segments of every configured source under DIR/data
   (embedded procedural scenes by default; nothing needs downloading);
2. report: superpixel / superpoint statistics per source and kind (DIR/data_report.json);
3. pretrain: image-to-LiDAR distillation from the frozen teacher (DIR/checkpoints, orbax;
   DIR/metrics.jsonl), resuming from the latest checkpoint;
4. probe: linear probing of the pretrained backbone and of a random-initialised one on the
   embedded validation scenes (DIR/eval.json), both mIoU printed.
Other jobs (config.job): linear_probe, finetune, robustness, panoptic, detection, zeroshot on a pretrained backbone; prepare
alone (`--shard i/n` takes every n-th item, for a job array over a real dataset).
The config is validated before anything runs, and the workdir is locked while the job runs.
DIR/pictures holds a frame of each source with its superpixels, its temporal pair, the loss
curves, the prediction of each model on a val scan and (robustness) the corruption panel.
This module holds the flags, the locks and the error line; jobs.py what each job does,
viz/job_pictures.py what it draws.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path

import jax

from .common.errors import ExpectedError
from .common.lock import hold, hold_data
from .config_check import validate
from .jobs import after_prepare
from .prepared.prepare import prepare
from .sparse import native
from .train.distributed import maybe_initialize_distributed


def run(config, workdir, shard: tuple[int, int] = (0, 1)) -> dict:
    validate(config)  # before any work: every problem named at once
    dc = config.distributed
    with hold(workdir, f".process{dc.process_id}" if dc.enabled and dc.num_processes > 1 else ""), \
            jax.default_matmul_precision(str(config.model.matmul_precision)), \
            native.configured(str(config.model.sparse_kernel)):  # both read when a step is traced
        return _run(config, Path(workdir), shard)


def _run(config, workdir: Path, shard) -> dict:
    maybe_initialize_distributed(config.distributed)  # before any JAX computation
    if config.job == "prepare":
        return {"dataset": str(prepare(config, workdir, shard=shard))}
    if shard != (0, 1):
        raise ValueError("--shard splits the preparation only (config.job=prepare)")
    root = prepare(config, workdir)  # checks the data once; prepares only what is missing
    with hold_data(root):  # read from here on: no other job may re-prepare it meanwhile
        return after_prepare(config, workdir, root)


def enable_compilation_cache():
    """Re-runs and resumed runs reuse compiled programs (XLA compile is a large share on CPU)."""
    import jax

    path = os.environ.get("LARGEAD_JAX_CACHE", os.path.expanduser("~/.cache/largead_jax/xla"))
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def main():
    from .common.cli import run as cli_run

    enable_compilation_cache()

    def extra(flags):
        flags.DEFINE_string("shard", "0/1", "i/n: with config.job=prepare, prepare every n-th item starting at i")

    def job(config, workdir, flags):
        try:
            i, n = (int(v) for v in flags.shard.split("/"))
        except ValueError:
            raise SystemExit(f"error: --shard {flags.shard!r}: expected i/n") from None
        if not 0 <= i < n:
            raise SystemExit(f"error: --shard {flags.shard!r}: expected i/n with n >= 1 and 0 <= i < n")
        if (i, n) != (0, 1) and config.job != "prepare":
            raise SystemExit(f"error: --shard {flags.shard!r} splits the preparation only (--config.job=prepare), "
                             f"not a {config.job!r} job")
        with reported_errors():
            run(config, workdir, (i, n))

    cli_run(job, extra)


@contextlib.contextmanager
def reported_errors():
    """Expected failures (bad config, bad data, a busy workdir, a full disk) end the job with
    their message and exit status 1, not a traceback of hundreds of lines; LARGEAD_TRACEBACK=1
    shows the traceback too."""
    try:
        yield
    except BaseException as e:
        expected = isinstance(e, ExpectedError) or (isinstance(e, OSError) and e.filename is not None)
        if not expected or os.environ.get("LARGEAD_TRACEBACK") == "1":
            raise
        import sys

        where = f" ({e.filename})" if isinstance(e, OSError) and e.filename and str(e.filename) not in str(e) else ""
        print(f"error: {type(e).__name__}: {e}{where}", file=sys.stderr)
        raise SystemExit(1) from None


if __name__ == "__main__":
    main()
