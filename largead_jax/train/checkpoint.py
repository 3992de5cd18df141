"""Orbax checkpoints of a train state (a pytree) plus a small JSON record.

The record holds the step (which fixes the loader position: batches are a function of
(seed, step)) and the seed, so a run restarted with the same command continues exactly.
"""
from __future__ import annotations

import json
from pathlib import Path

import jax
import orbax.checkpoint as ocp


class Checkpointer:
    def __init__(self, directory, save_every: int, keep: int):
        self.dir = Path(directory).absolute()
        opts = ocp.CheckpointManagerOptions(save_interval_steps=max(1, int(save_every)), max_to_keep=int(keep),
                                            enable_async_checkpointing=False, create=True)
        self.mngr = ocp.CheckpointManager(self.dir, options=opts)

    def latest_step(self):
        return self.mngr.latest_step()

    def save(self, step: int, state, meta: dict, force: bool = False) -> bool:
        return self.mngr.save(int(step), args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                                  meta=ocp.args.JsonSave(meta)), force=force)

    def restore(self, like_state, step=None):
        step = self.mngr.latest_step() if step is None else step
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, like_state)
        out = self.mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract),
                                                               meta=ocp.args.JsonRestore()))
        return out["state"], out["meta"]

    def resume(self, state, metrics_path: Path):
        """(state, meta, start step): the latest checkpoint with the metric lines past it dropped
        (they will be logged again), or (state, None, 0) with any stale metrics file removed."""
        if self.latest_step() is None:
            Path(metrics_path).unlink(missing_ok=True)
            return state, None, 0
        state, meta = self.restore(state)
        trim_metrics(Path(metrics_path), int(meta["step"]))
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
    as saved (numpy arrays), without building the train state it came from."""
    import warnings

    import numpy as np

    d = Path(directory).absolute()
    if not d.is_dir():
        raise FileNotFoundError(f"{d}: no checkpoint folder (point at WORKDIR/checkpoints of a pretraining run)")
    mngr = ocp.CheckpointManager(d, options=ocp.CheckpointManagerOptions(create=False))
    try:
        step = mngr.latest_step() if step is None else int(step)
        if step is None:
            raise FileNotFoundError(f"{d}: no checkpoint in this folder")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # orbax warns when restoring without a template
            out = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(),
                                                             meta=ocp.args.JsonRestore()))
    finally:
        mngr.close()
    state = jax.tree_util.tree_map(np.asarray, out["state"])
    try:
        return state["params"]["backbone"], state["batch_stats"]["backbone"], dict(out["meta"])
    except KeyError:
        raise ValueError(f"{d}/{step}: not a pretraining checkpoint (no params/backbone)") from None


def trim_metrics(path: Path, last_step: int):
    """Drop metric lines (JSON per line, with a "step") past last_step."""
    if not path.exists():
        return
    keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= last_step]
    path.write_text("".join(ln + "\n" for ln in keep))
