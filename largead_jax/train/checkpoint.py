"""Orbax checkpoints of a train state (a pytree) plus a small JSON record.

The record holds the step (which fixes the loader position: batches are a function of
(seed, step)) and the seed, so a run restarted with the same command continues exactly.
"""
from __future__ import annotations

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

    def close(self):
        self.mngr.wait_until_finished()
        self.mngr.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
