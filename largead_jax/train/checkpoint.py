"""Orbax checkpoints of a train state (a pytree) plus a small JSON record.

The record holds the step (which fixes the loader position: batches are a function of
(seed, step)), the seed, and the fingerprint of the config parts the state depends on with those
parts themselves, so that a run restarted with the same command continues exactly, and a run
with another config is refused with the keys that differ instead of resuming someone else's
state. A checkpoint that cannot be restored (a file lost or truncated) is moved aside to
`<dir>.damaged/<step>` with a warning, and the newest intact one is used.
"""
from __future__ import annotations

import errno
import json
import logging
import shutil
import time
from pathlib import Path

import jax
import orbax.checkpoint as ocp

from ..common.errors import ExpectedError
from ..common.fingerprint import differences, fingerprint
from .metric_log import read_metrics

logging.getLogger("absl").setLevel(logging.WARNING)  # orbax narrates every file it writes at INFO
log = logging.getLogger(__name__)


class CheckpointError(ExpectedError, RuntimeError):
    """No usable checkpoint, or one made by another config."""


class _Restart(CheckpointError):
    """A checkpoint of another config, with restart requested."""


class _Damaged(ValueError):
    """A checkpoint's own record is missing or garbled."""


# tensorstore status codes and orbax messages that prove a step's files are lost, cut, garbled or
# of another structure; anything else (UNAVAILABLE, DEADLINE_EXCEEDED, an I/O error, no memory)
# may pass, and is never a reason to move a checkpoint
_DAMAGE = ("NOT_FOUND", "OUT_OF_RANGE", "DATA_LOSS", "Error decoding", "does not exist", "tree structure",
           "do not match", "Requested byte range")
_TRANSIENT = ("UNAVAILABLE", "DEADLINE_EXCEEDED", "RESOURCE_EXHAUSTED", "ABORTED", "CANCELLED", "Input/output error",
              "Cannot allocate memory", "Stale file handle", "timed out", "Connection")


def proven_damage(err: BaseException) -> bool:
    if isinstance(err, (_Damaged, FileNotFoundError, json.JSONDecodeError)):
        return True
    if isinstance(err, (MemoryError, OSError)):  # EIO, ENOMEM, ESTALE, a lost permission: the medium, not the files
        return False
    text = str(err)
    return not any(t in text for t in _TRANSIENT) and any(d in text for d in _DAMAGE)


def _first_line(err) -> str:
    return str(err).splitlines()[0][:200] if str(err) else ""


class Checkpointer:
    def __init__(self, directory, save_every: int, keep: int, read_only: bool = False):
        """read_only: a reader of another job's checkpoints (export, a downstream job's
        backbone): it creates, deletes and moves nothing there."""
        self.dir = Path(directory).absolute()
        self.read_only = read_only
        self.opts = ocp.CheckpointManagerOptions(save_interval_steps=max(1, int(save_every)), max_to_keep=int(keep),
                                                 enable_async_checkpointing=False, create=not read_only,
                                                 read_only=read_only)
        self.mngr = ocp.CheckpointManager(self.dir, options=self.opts)

    def latest_step(self):
        return self.mngr.latest_step()

    def save(self, step: int, state, meta: dict, force: bool = False) -> bool:
        """Write a step; a failure (a full disk, a lost permission) is one OSError naming the step,
        not tensorstore's spec dump and orbax's leftover tasks. The step's unfinished files stay in
        orbax's temporary folder, which a resume never reads: the run resumes from the previous one."""
        try:
            return self.mngr.save(int(step), args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                                      meta=ocp.args.JsonSave(meta)), force=force)
        except Exception as e:  # noqa: BLE001 - tensorstore raises ValueError with a status code, the OS OSError
            self._quiet_cleanup()
            text = str(e)
            full = getattr(e, "errno", None) == errno.ENOSPC or "RESOURCE_EXHAUSTED" in text or "No space left" in text
            code = errno.ENOSPC if full else getattr(e, "errno", None) or errno.EIO
            why = "no space left on the device" if full else f"{type(e).__name__}: {_first_line(e)}"
            raise OSError(code, f"writing checkpoint {self.dir}/{step}: {why}; the run resumes from the previous "
                                "checkpoint once this is fixed", str(self.dir / str(step))) from None

    def _restore_step(self, like_state, step):
        abstract = None if like_state is None else jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, like_state)
        out = self.mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract),
                                                               meta=ocp.args.JsonRestore()))
        return out["state"], dict(out["meta"])

    def restore(self, like_state, meta_check=None):
        """(state, meta) of the newest restorable checkpoint. `meta_check(meta)` runs on each
        candidate's record first (and raises to refuse it). A step proven damaged (a file lost,
        cut or undecodable, a structure that does not match) is moved aside (by the owner of the folder) or passed over (by a read-only reader); any other failure (an I/O error of a
        flaky filesystem, no memory) is not evidence of damage: it stops here, touching nothing."""
        for step in sorted(self.mngr.all_steps(), reverse=True):
            try:
                meta = self._meta(step)
                if meta_check is not None:
                    meta_check(meta)
                return (*self._restore_step(like_state, step),)
            except CheckpointError:
                raise
            except Exception as e:  # noqa: BLE001 - orbax / tensorstore raise many types for a damaged step
                self._quiet_cleanup()
                if not proven_damage(e):
                    raise CheckpointError(
                        f"{self.dir}/{step}: could not be read ({type(e).__name__}: {_first_line(e)}); this is not "
                        "a sign of damage, so nothing was moved: run again once the filesystem or memory is back"
                    ) from None
                if not self.read_only:
                    self._set_aside(step, e)
                else:
                    log.warning("checkpoint %s/%s is damaged (%s: %s); using the previous one", self.dir, step,
                                type(e).__name__, _first_line(e))
        raise CheckpointError(f"{self.dir}: no intact checkpoint left")

    def _meta(self, step) -> dict:
        path = self.dir / str(step) / "meta" / "metadata"
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            raise _Damaged(f"record {path} is missing") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise _Damaged(f"unreadable record {path}: {e}") from None

    def _quiet_cleanup(self):
        """A failed restore leaves orbax's asyncio tasks behind; collected later, each prints
        'Event loop is closed'. Close the manager and collect them now, silently."""
        import gc
        import sys

        hook = sys.unraisablehook
        sys.unraisablehook = lambda *a: None
        try:
            self.mngr.close()
            gc.collect()
        finally:
            sys.unraisablehook = hook
        self.mngr = ocp.CheckpointManager(self.dir, options=self.opts)

    def _set_aside(self, step, err):
        """Move a damaged step to <dir>.damaged/<step> (an earlier copy of that step is kept:
        the new one gets the next free <step>.<k>)."""
        base = self.dir.parent / f"{self.dir.name}.damaged"
        base.mkdir(parents=True, exist_ok=True)
        dest, k = base / str(step), 0
        while dest.exists():
            k += 1
            dest = base / f"{step}.{k}"
        shutil.move(str(self.dir / str(step)), dest)
        log.warning("checkpoint %s/%s is damaged (%s: %s); moved to %s, trying the previous one", self.dir, step,
                    type(err).__name__, _first_line(err), dest)
        self.mngr.reload()

    def resume(self, state, metrics_path: Path, config_parts: dict | None = None, restart: bool = False,
               owns_metrics: bool = True):
        """(state, meta, start step): the latest intact checkpoint with the metric lines past it
        dropped (they will be logged again), or (state, None, 0) with any stale metrics file
        removed. config_parts: the flattened config the state depends on; a checkpoint made
        from other values is refused (restart=False) or moved aside with its metrics (True).
        owns_metrics=False (the other processes of a multi-process job) leaves the metrics file
        to process 0: a late process removing it would delete the lines process 0 is writing."""
        metrics_path = Path(metrics_path)
        if self.latest_step() is None:
            if owns_metrics and metrics_path.exists():
                if (self.dir.parent / f"{self.dir.name}.damaged").is_dir() and metrics_path.stat().st_size:
                    # the history of a run whose checkpoints were all damaged is kept, not overwritten
                    keep = metrics_path.with_name(f"{metrics_path.name}.before-damage-{time.strftime('%Y%m%d-%H%M%S')}")
                    metrics_path.rename(keep)
                    log.warning("no intact checkpoint: starting over; the metrics so far are in %s", keep)
                else:
                    metrics_path.unlink()
            return state, None, 0
        want = None if config_parts is None else fingerprint(config_parts)

        def check(meta):
            if want is None or meta.get("fingerprint") == want:
                return
            diff = differences(meta.get("config", {}), config_parts) or ["(a record without its config)"]
            if restart:
                raise _Restart()
            raise CheckpointError(
                f"{self.dir} holds checkpoints of another config; these keys differ:\n    " + "\n    ".join(diff)
                + "\n  use another --workdir, or set --config.restart=True to move them aside and start over")

        try:
            state, meta = self.restore(state, check)
        except _Restart:
            stamp = time.strftime("%Y%m%d-%H%M%S")
            self.close()
            for p in (self.dir, metrics_path) if owns_metrics else (self.dir,):
                if p.exists():
                    p.rename(p.with_name(f"{p.name}.stale-{stamp}"))
            log.warning("config changed: moved %s and %s aside (*.stale-%s); starting over", self.dir, metrics_path,
                        stamp)
            self.mngr = ocp.CheckpointManager(self.dir, options=self.opts)
            return state, None, 0
        if owns_metrics:
            trim_metrics(metrics_path, int(meta["step"]))
        return state, meta, int(meta["step"])

    def close(self):
        self.mngr.wait_until_finished()
        self.mngr.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def load_backbone(directory, step=None):
    """(params, batch_stats, meta) of the backbone in a pretraining checkpoint folder, restored
    as saved (numpy arrays), without building the train state it came from; the newest intact
    checkpoint unless `step` is given."""
    import warnings

    import numpy as np

    d = Path(directory).absolute()
    if not d.is_dir():
        raise CheckpointError(f"{d}: no checkpoint folder (point at WORKDIR/checkpoints of a pretraining run)")
    ck = Checkpointer(d, 1, 1_000_000, read_only=True)
    try:
        if ck.latest_step() is None:
            raise CheckpointError(f"{d}: no checkpoint in this folder")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # orbax warns when restoring without a template
            if step is None:  # a damaged step is passed over, never moved: the folder is another job's
                state, meta = ck.restore(None)
            else:
                state, meta = ck._restore_step(None, int(step))
    finally:
        ck.close()
    state = jax.tree_util.tree_map(np.asarray, state)
    try:
        return state["params"]["backbone"], state["batch_stats"]["backbone"], dict(meta)
    except KeyError:
        raise CheckpointError(f"{d}: not a pretraining checkpoint (no params/backbone)") from None


def trim_metrics(path: Path, last_step: int):
    """Drop metric lines (JSON per line, with a "step") past last_step."""
    if not path.exists():
        return
    keep = [r for r in read_metrics(path) if r["step"] <= last_step]  # a cut last line goes too
    path.write_text("".join(json.dumps(r) + "\n" for r in keep))
