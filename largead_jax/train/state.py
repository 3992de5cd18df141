"""The train state of every job: step, parameters, batch statistics, optimizer state.

One typed pytree (a flax.struct dataclass, as the flax examples' TrainState) instead of a dict
of four keys per job. The optimizer is not part of it: each job's spec builds its optimizer inside
the compiled step, so the state holds arrays only and checkpoints hold exactly the state. Orbax
stores the fields by name, so checkpoints written when the state was a dict of the same four keys
restore into it (and the other way round).
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct


@struct.dataclass
class TrainState:
    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any

    @classmethod
    def create(cls, params, batch_stats, tx: optax.GradientTransformation) -> "TrainState":
        return cls(step=jnp.zeros((), jnp.int32), params=params, batch_stats=batch_stats, opt_state=tx.init(params))

    def apply_gradients(self, grads, batch_stats, tx: optax.GradientTransformation) -> "TrainState":
        """One optimizer update; `batch_stats` are the ones the forward pass computed."""
        updates, opt_state = tx.update(grads, self.opt_state, self.params)
        return self.replace(step=self.step + 1, params=optax.apply_updates(self.params, updates),
                            batch_stats=batch_stats, opt_state=opt_state)

    @property
    def variables(self) -> dict:
        """What a flax module's apply takes."""
        return {"params": self.params, "batch_stats": self.batch_stats}

    @property
    def backbone(self) -> tuple:
        """(params, batch_stats) of the backbone: what pretraining hands to the downstream jobs."""
        return self.params["backbone"], self.batch_stats["backbone"]


def gradient_step(state: TrainState, loss_fn: Callable, tx: optax.GradientTransformation):
    """(new state, loss) for `loss_fn(params) -> (loss, updated batch_stats)`: the supervised
    update that fine-tuning, detection and zero-shot distillation share."""
    (loss, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    return state.apply_gradients(grads, batch_stats, tx), loss
