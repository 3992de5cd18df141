"""The jitted pretraining step: `train_step(state, batch, teacher_vars, weights, spec=...)`.

`StepSpec` holds everything the compiled program depends on besides array shapes (the
network, the teacher module, the objective, the optimizer, the device mesh); it is the step's
static argument, so jax.jit's own cache compiles once per spec and capacity class, and two
configs that differ only in data settings or loss weights share one program.

The global batch holds `num_shards` shards on its leading axis (loader.py). The step is a
`shard_map` over a 1-D device mesh ("data"): each device takes num_shards / devices shards and
vmaps over them ("shard"). Batch norm is synchronised over both axes, each shard's InfoNCE uses
the negatives of its own shard, and gradients are averaged over devices, so the result does not
depend on how many devices share the batch.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, PartitionSpec as P

from ..models.pretrain_net import PretrainNet
from .batch import shard
from .distributed import data_mesh
from .objective import Objective, loss_terms
from .state import TrainState


@dataclasses.dataclass(frozen=True)
class OptimizerSpec:
    steps: int
    lr: float
    weight_decay: float
    warmup_frac: float
    clip_norm: float

    def build(self):
        """(AdamW with global-norm clipping, its one-cycle schedule)."""
        sched = optax.cosine_onecycle_schedule(transition_steps=max(self.steps, 1), peak_value=self.lr,
                                               pct_start=self.warmup_frac, div_factor=25.0, final_div_factor=1e3)
        return optax.chain(optax.clip_by_global_norm(self.clip_norm),
                           optax.adamw(sched, weight_decay=self.weight_decay)), sched


@dataclasses.dataclass(frozen=True)
class StepSpec:
    arch: str
    width: float
    embed_dim: int
    compute_dtype: str
    teacher: Any              # the frozen teacher's flax module (its variables are an input)
    image_hw: tuple
    objective: Objective
    optimizer: OptimizerSpec
    mesh: Mesh
    local_shards: int         # shards per device: >1 vmaps over them

    @classmethod
    def from_config(cls, config, teacher, devices=None) -> "StepSpec":
        mc, pc = config.model, config.pretrain
        shards = int(pc.num_shards)
        mesh = data_mesh(shards, int(pc.num_devices), devices)
        return cls(mc.arch, float(mc.width), int(mc.embed_dim), str(mc.compute_dtype), teacher,
                   tuple(int(v) for v in pc.image_hw),
                   Objective.from_config(config),
                   OptimizerSpec(int(pc.steps), float(pc.lr), float(pc.weight_decay), float(pc.warmup_frac),
                                 float(pc.clip_norm)), mesh, shards // mesh.size)

    def net(self, synchronised: bool = True) -> PretrainNet:
        """The network; batch norm synchronised over the shard axes (none for initialisation)."""
        axes = (("shard", "data") if self.local_shards > 1 else ("data",)) if synchronised else ()
        return PretrainNet(self.arch, self.width, self.embed_dim, bn_axes=axes, compute_dtype=self.compute_dtype)


def _teacher_features(spec: StepSpec, teacher_vars, images):
    return jax.lax.stop_gradient(spec.teacher.apply(teacher_vars, images))


@functools.partial(jax.jit, static_argnames="spec")
def init_state(batch, teacher_vars, seed, spec: StepSpec):
    """The initial train state, parameters drawn from `seed` (a traced int: one compile for
    every seed); `batch` is one shard."""
    feats = _teacher_features(spec, teacher_vars, batch.images)
    v = spec.net(synchronised=False).init(jax.random.key(seed), batch.point_feats, batch.sparse, feats, spec.image_hw,
                                          train=True)
    return TrainState.create(v["params"], v["batch_stats"], spec.optimizer.build()[0])


def shard_loss(params, batch_stats, b, teacher_vars, weights, spec: StepSpec):
    """(weighted total, (terms, updated batch statistics)) of one shard."""
    feats = _teacher_features(spec, teacher_vars, b.images)
    (pe, ie), upd = spec.net().apply({"params": params, "batch_stats": batch_stats}, b.point_feats, b.sparse, feats,
                                     spec.image_hw, train=True, mutable=["batch_stats"])
    terms = loss_terms(pe, ie, b, spec.objective)
    return sum(weights[k] * v for k, v in terms.items()), (terms, upd["batch_stats"])


def device_gradients(state, lb, teacher_vars, weights, spec: StepSpec):
    """(gradients averaged over devices, this device's loss, terms, synchronised batch
    statistics) for the shards `lb` of one device."""

    def loss_fn(params):
        if spec.local_shards == 1:  # unbatched: under vmap the conv's loop would run as long as the longest shard's
            tot, (terms, stats) = shard_loss(params, state.batch_stats, shard(lb, 0), teacher_vars, weights, spec)
            return tot, jax.tree_util.tree_map(lambda a: a[None], (terms, stats))
        tot, (terms, stats) = jax.vmap(lambda b: shard_loss(params, state.batch_stats, b, teacher_vars, weights, spec),
                                       axis_name="shard")(lb)
        return tot.mean(), (terms, stats)

    (total, (terms, stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    grads = jax.lax.pmean(grads, "data")
    stats = jax.tree_util.tree_map(lambda a: a[0], stats)  # synchronised: equal on every shard
    return grads, total, terms, stats


def _device_step(state, lb, teacher_vars, weights, spec: StepSpec):
    grads, total, terms, stats = device_gradients(state, lb, teacher_vars, weights, spec)
    tx, schedule = spec.optimizer.build()
    new = state.apply_gradients(grads, stats, tx)
    metrics = {"loss": jax.lax.pmean(total, "data"), "grad_norm": optax.tree.norm(grads),
               "lr": schedule(state.step)}
    metrics.update({f"loss_{k}": jax.lax.pmean(v.mean(), "data") for k, v in terms.items()})
    return new, metrics


def _over_mesh(fn, spec: StepSpec, out_specs):
    return jax.shard_map(functools.partial(fn, spec=spec), mesh=spec.mesh, in_specs=(P(), P("data"), P(), P()),
                         out_specs=out_specs, check_vma=False)


@functools.partial(jax.jit, static_argnames="spec", donate_argnums=0)
def train_step(state, batch, teacher_vars, weights, spec: StepSpec):
    """One optimisation step of the global batch -> (new state, metrics)."""
    return _over_mesh(_device_step, spec, (P(), P()))(state, batch, teacher_vars, weights)


@functools.partial(jax.jit, static_argnames="spec")
def batch_gradients(state, batch, teacher_vars, weights, spec: StepSpec):
    """(gradients, loss, batch statistics) of the global batch, as train_step computes them."""

    def local(state, lb, tv, w, spec):
        g, total, _, stats = device_gradients(state, lb, tv, w, spec)
        return g, jax.lax.pmean(total, "data"), stats

    return _over_mesh(local, spec, (P(), P(), P()))(state, batch, teacher_vars, weights)


_HEADS = ("point_head", "image_head")


@jax.jit
def _backbone_norm(grads):
    return optax.tree.norm({k: v for k, v in grads.items() if k not in _HEADS})


def term_gradient_norms(state, batch, teacher_vars, weights, spec: StepSpec) -> dict:
    """{term: norm of the backbone's gradient of weight * term} on this batch, before clipping:
    the terms' balance in an update, which the clipped sum hides. One backward per term through
    batch_gradients (the weights are an input: one compiled program serves every term)."""
    out = {}
    for t in spec.objective.terms:
        only = {k: jnp.where(k == t, v, jnp.zeros_like(v)) for k, v in weights.items()}
        grads, _, _ = batch_gradients(state, batch, teacher_vars, only, spec=spec)
        out[t] = float(_backbone_norm(grads))
    return out
