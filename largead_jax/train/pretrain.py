"""Image-to-LiDAR pretraining: the jit train step, the loop, checkpoints, metrics (Eq. 12).

`pretrain(config, workdir)` trains from the prepared data under WORKDIR/data, writes
WORKDIR/checkpoints (orbax) and WORKDIR/metrics.jsonl, and resumes from the latest checkpoint
when one exists.
"""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from .. import losses
from ..data.prepare import dataset_dir
from ..models.pretrain_model import Pretrainer
from ..models.teachers import build_teacher
from .checkpoint import Checkpointer
from .loader import PretrainLoader

log = logging.getLogger(__name__)
logging.getLogger("absl").setLevel(logging.WARNING)  # orbax logs every file it writes at INFO


def make_optimizer(pc):
    sched = optax.cosine_onecycle_schedule(transition_steps=max(int(pc.steps), 1), peak_value=float(pc.lr),
                                           pct_start=float(pc.warmup_frac), div_factor=25.0, final_div_factor=1e3)
    return optax.chain(optax.clip_by_global_norm(float(pc.clip_norm)),
                       optax.adamw(sched, weight_decay=float(pc.weight_decay))), sched


def device_batch(batch: dict, mesh=None) -> dict:
    """The arrays the jit step reads (host-only entries start with '_').

    With several processes (jax.distributed), each contributes the shards of its own devices and
    the global arrays are assembled with make_array_from_process_local_data."""
    arrays = {k: v for k, v in batch.items() if not k.startswith("_")}
    if mesh is None or jax.process_count() == 1:
        return arrays
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
    n_local = sum(d.process_index == jax.process_index() for d in mesh.devices.flat)
    first = sorted(i for i, d in enumerate(mesh.devices.flat) if d.process_index == jax.process_index())[0]

    def local(a):
        per = a.shape[0] // mesh.size
        return a[first * per:(first + n_local) * per]

    return {k: jax.make_array_from_process_local_data(sharding, local(v), v.shape) for k, v in arrays.items()}


def maybe_initialize_distributed(config) -> None:
    """jax.distributed.initialize() when config.distributed.enabled (multi-host runs; the
    launcher starts one process per host)."""
    dc = config.get("distributed")
    if dc is None or not dc.enabled:
        return
    kw = {}
    if dc.coordinator_address:
        kw = dict(coordinator_address=dc.coordinator_address, num_processes=int(dc.num_processes),
                  process_id=int(dc.process_id))
    jax.distributed.initialize(**kw)  # with no arguments it reads SLURM / cluster variables


def segment_sizes(config) -> dict:
    """Static segment counts per shard, shared by the loader's id offsets and the losses."""
    pc, lc = config.pretrain, config.loss
    per = int(pc.batch_size) // int(pc.get("num_shards", 1))
    return {"superpixels": per * int(pc.cameras_per_scan) * int(pc.max_superpixels_per_image),
            "temporal": per // 2 * int(pc.get("max_temporal_segments", 256)),
            "sources": len(config.data.sources), "classes": int(lc.get("cdp", {}).get("num_classes", 0))}


def cross_source_term(point_emb, batch, num_sources: int, num_classes: int, temperature: float):
    """L_cdp over every pair of sources in the shard: superpoints pooled per (source, VFM class),
    cross_source_loss per pair, averaged over the pairs that share at least one class."""
    src = batch["source"][jnp.clip(batch["point_batch"], 0)]
    cls = batch["point_cls"]
    ids = jnp.where((cls >= 0) & batch["point_mask"], src * num_classes + cls, -1)
    pooled, counts = losses.segment_mean(point_emb, ids, num_sources * num_classes)
    pooled = pooled.reshape(num_sources, num_classes, -1)
    valid = (counts > 0).reshape(num_sources, num_classes)
    total, pairs = 0.0, 0.0
    for m in range(num_sources):
        for n in range(m + 1, num_sources):
            use = (valid[m] & valid[n]).any()
            lmn = losses.cross_source_loss(pooled[m], pooled[n], valid[m], valid[n], temperature)
            total = total + jnp.where(use, lmn, 0.0)
            pairs = pairs + use
    return total / jnp.maximum(pairs, 1.0)


def loss_terms(point_emb, pixel_emb, batch, config, sizes):
    """Every enabled loss term, unweighted: the wiring of features to losses lives here only."""
    lc, tau = config.loss, float(config.pretrain.temperature)
    d = pixel_emb.shape[-1]
    terms = {}
    if lc.vfm.enabled:  # L_vfm / L_slic depending on the superpixel kind
        terms["vfm"] = losses.superpixel_loss(point_emb, batch["point_sp"], pixel_emb.reshape(-1, d),
                                              batch["pixel_sp"].reshape(-1), sizes["superpixels"], tau)
    T = sizes["temporal"]
    if "point_tmp0" in batch:
        t0, t1 = batch["point_tmp0"], batch["point_tmp1"]
        # per-point terms on the loader's sample of segmented points (prototypes use every point)
        idx = batch["tmp_sample"]
        ok = idx >= 0
        qe = point_emb[jnp.maximum(idx, 0)]
        q0, q1 = jnp.where(ok, t0[jnp.maximum(idx, 0)], -1), jnp.where(ok, t1[jnp.maximum(idx, 0)], -1)
    if lc.get("tmp", {}).get("enabled", False):  # Eq. 4 between the frames of each pair
        terms["tmp"] = losses.temporal_consistency_loss(point_emb, t0, point_emb, t1, T, tau, queries=(qe, q0, qe, q1))
    if lc.get("p2s", {}).get("enabled", False):  # Eq. 5 within each frame (prototypes "at timestamp t"), averaged
        terms["p2s"] = 0.5 * (losses.point_to_segment_loss(point_emb, t0, T, tau, queries=(qe, q0))
                              + losses.point_to_segment_loss(point_emb, t1, T, tau, queries=(qe, q1)))
    if lc.get("cdp", {}).get("enabled", False) and sizes["sources"] > 1:  # Eq. 10
        terms["cdp"] = cross_source_term(point_emb, batch, sizes["sources"], sizes["classes"], tau)
    return terms


class Pretraining:
    """Model, teacher, optimizer and the jitted, data-parallel step for one config.

    The global batch holds `num_shards` shards on its leading axis (loader.py). The step is a
    `shard_map` over a 1-D device mesh ("data"): each device takes num_shards / devices shards
    and vmaps over them ("shard"). Batch norm is synchronised over both axes, each shard's
    InfoNCE uses the negatives of its own shard, and gradients are averaged over devices, so the
    result does not depend on how many devices share the batch.
    """

    def __init__(self, config, devices=None):
        self.config = config
        mc, tc, pc = config.model, config.teacher, config.pretrain
        self.teacher, self.teacher_vars, _, self.teacher_stride = build_teacher(tc.name, tc.weights, tc.get("endpoint"),
                                                                              seed=int(config.seed))
        self.tx, self.schedule = make_optimizer(pc)
        self.image_hw = tuple(pc.image_hw)
        shards = int(pc.get("num_shards", 1))
        self.sizes = segment_sizes(config)
        devices = list(jax.devices() if devices is None else devices)
        n = int(pc.get("num_devices", 0)) or len(devices)
        n = min(n, len(devices))
        while shards % n:  # the largest device count that divides the shards
            n -= 1
        self.mesh = jax.sharding.Mesh(np.array(devices[:n]), ("data",))
        # One shard per device runs unbatched: under vmap the conv's loop over its real blocks
        # would become a select-guarded loop as long as the longest shard's.
        self.local_shards = shards // n
        axes = ("shard", "data") if self.local_shards > 1 else ("data",)
        self.model = Pretrainer(mc.arch, float(mc.width), int(mc.embed_dim), bn_axes=axes)
        self.teacher_vars = self.replicate(self.teacher_vars)
        self._jit_step = jax.jit(self._step, donate_argnums=0)
        self.weights = self.loss_weights(config)

    def loss_weights(self, config) -> dict:
        """The enabled terms' weights as replicated arrays: the step takes them as an argument,
        so configs that differ only in weights (a sweep) share one compiled step."""
        w = {k: jnp.float32(v.weight) for k, v in config.loss.items() if v.enabled}
        return self.replicate(w)

    def step_fn(self, state, gb, teacher_vars, weights=None):
        """One optimisation step of the global batch; weights default to this config's."""
        return self._jit_step(state, gb, teacher_vars, self.weights if weights is None else weights)

    def replicate(self, tree):
        """Place a pytree on every device of the mesh, as the step returns its state: an input
        placed otherwise would make jit trace the step a second time."""
        return jax.device_put(tree, jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec()))

    def teacher_features(self, teacher_vars, images):
        return jax.lax.stop_gradient(self.teacher.apply(teacher_vars, images))

    def init_state(self, batch, seed=None):
        """Initial train state (parameters drawn with `seed`, default config.seed)."""
        b = jax.tree_util.tree_map(lambda a: a[0], device_batch(batch))  # shapes of one shard
        seed = int(self.config.seed if seed is None else seed)

        def init(b, tv):
            feats = self.teacher_features(tv, b["images"])
            model = Pretrainer(self.model.arch, self.model.width, self.model.embed_dim)  # unsynchronised: no axes
            v = model.init(jax.random.key(seed), b["point_feats"], b, feats, self.image_hw, train=True)
            return {"params": v["params"], "batch_stats": v["batch_stats"], "opt_state": self.tx.init(v["params"]),
                    "step": jnp.zeros((), jnp.int32)}

        return self.replicate(jax.jit(init)(b, self.teacher_vars))

    def _local_grads(self, state, lb, teacher_vars, weights):
        """Device-averaged gradients, loss, terms and synchronised batch statistics."""

        def one_shard(params, b):
            feats = self.teacher_features(teacher_vars, b["images"])
            (pe, ie), upd = self.model.apply({"params": params, "batch_stats": state["batch_stats"]}, b["point_feats"], b,
                                             feats, self.image_hw, train=True, mutable=["batch_stats"])
            terms = loss_terms(pe, ie, b, self.config, self.sizes)
            return sum(weights[k] * v for k, v in terms.items()), (terms, upd["batch_stats"])

        def loss_fn(params):
            if self.local_shards == 1:
                tot, (terms, stats) = one_shard(params, jax.tree_util.tree_map(lambda a: a[0], lb))
                return tot, jax.tree_util.tree_map(lambda a: a[None], (terms, stats))
            tot, (terms, stats) = jax.vmap(lambda b: one_shard(params, b), axis_name="shard")(lb)
            return tot.mean(), (terms, stats)

        (total, (terms, stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state["params"])
        grads = jax.lax.pmean(grads, "data")
        stats = jax.tree_util.tree_map(lambda a: a[0], stats)  # synchronised: equal on every shard
        return grads, total, terms, stats

    def _local_step(self, state, lb, teacher_vars, weights):
        grads, total, terms, stats = self._local_grads(state, lb, teacher_vars, weights)
        updates, opt_state = self.tx.update(grads, state["opt_state"], state["params"])
        new = {"params": optax.apply_updates(state["params"], updates), "batch_stats": stats, "opt_state": opt_state,
               "step": state["step"] + 1}
        metrics = {"loss": jax.lax.pmean(total, "data"), "grad_norm": optax.tree.norm(grads),
                   "lr": self.schedule(state["step"])}
        metrics.update({f"loss_{k}": jax.lax.pmean(v.mean(), "data") for k, v in terms.items()})
        return new, metrics

    def _sharded(self, fn, out_specs):
        P = jax.sharding.PartitionSpec
        return jax.shard_map(fn, mesh=self.mesh, in_specs=(P(), P("data"), P(), P()), out_specs=out_specs,
                             check_vma=False)

    def _step(self, state, gb, teacher_vars, weights):
        P = jax.sharding.PartitionSpec
        return self._sharded(self._local_step, (P(), P()))(state, gb, teacher_vars, weights)

    def gradients(self, state, gb):
        """(grads, loss) of the global batch, as the step computes them (for tests and probes)."""
        P = jax.sharding.PartitionSpec

        def local(state, lb, tv, w):
            g, total, _, stats = self._local_grads(state, lb, tv, w)
            return g, jax.lax.pmean(total, "data"), stats

        return jax.jit(self._sharded(local, (P(), P(), P())))(state, gb, self.teacher_vars, self.weights)


_RUNS: dict = {}


# what only the data side reads: runs that differ in these share one traced step
_DATA_ONLY = ("superpixels", "id_mode", "misalignment_percent", "max_points_per_scan", "augment", "log_every",
              "checkpoint_every", "keep_checkpoints", "prefetch", "mixing", "temporal_points_per_scan")


def step_key(config) -> str:
    """The part of a config the jitted step depends on (model, teacher, losses, optimizer, shapes)."""
    pc = {k: v for k, v in config.pretrain.to_dict().items() if k not in _DATA_ONLY}
    # the weights are an input of the step (loss_weights), not part of what it traces
    loss = {k: {f: v for f, v in t.items() if f != "weight"} for k, t in config.loss.to_dict().items()}
    key = {"model": config.model.to_dict(), "teacher": config.teacher.to_dict(), "loss": loss,
           "pretrain": pc, "sources": len(config.data.sources)}
    if config.teacher.weights == "random":  # the seed draws a random teacher
        key["seed"] = int(config.seed)
    return json.dumps(key, sort_keys=True, default=str)


def pretraining_for(config) -> Pretraining:
    """One Pretraining per step key in a process, so that running the same step again (a resume,
    a second workdir, an ablation row that changes only the data or the seed) reuses the traced
    and compiled step instead of tracing it anew."""
    key = step_key(config)
    if key not in _RUNS:
        _RUNS[key] = Pretraining(config)
    return _RUNS[key]


def pretrain(config, workdir, progress: bool = True, stop_after: int | None = None):
    """Train config.pretrain.steps steps (resuming); returns (state, last metrics).

    stop_after: stop (as if killed) after that many steps of this call — for resume tests.
    """
    workdir = Path(workdir)
    pc = config.pretrain
    loader = PretrainLoader(config, dataset_dir(config, workdir))
    run = pretraining_for(config)
    weights = run.loss_weights(config)  # this config's, whichever config built the shared step
    first = loader.batch(0)
    state = run.init_state(first, int(config.seed))
    metrics_path = workdir / "metrics.jsonl"
    with Checkpointer(workdir / "checkpoints", pc.checkpoint_every, pc.keep_checkpoints) as ckpt:
        state, meta, start = ckpt.resume(state, metrics_path)
        if meta is not None:
            if int(meta["seed"]) != int(config.seed):
                raise ValueError(f"checkpoint in {workdir} was made with seed {meta['seed']}, config has {config.seed}")
            state = run.replicate(state)
            log.info("resuming from step %d", start)
        total = int(pc.steps)
        end = total if stop_after is None else min(total, start + int(stop_after))
        last = {}
        bar = tqdm(total=total, initial=start, desc="pretrain", disable=not progress, unit="step")
        t_prev = time.perf_counter()
        wait = 0.0
        with open(metrics_path, "a") as mf:
            it = loader.prefetch(start, end, int(pc.prefetch))
            while True:
                t_w = time.perf_counter()
                try:
                    step, batch = next(it)
                except StopIteration:
                    break
                wait += time.perf_counter() - t_w
                state, m = run.step_fn(state, device_batch(batch, run.mesh), run.teacher_vars, weights)
                done = step + 1
                if done % int(pc.log_every) == 0 or done == end:
                    m = {k: float(v) for k, v in jax.device_get(m).items()}
                    now = time.perf_counter()
                    n_steps = done - (last.get("step", start))
                    rec = {"step": done, **m, "steps_per_s": n_steps / (now - t_prev),
                           "scans_per_s": n_steps * int(pc.batch_size) / (now - t_prev),
                           "loader_wait_s": wait / max(n_steps, 1), **{k: v for k, v in batch["_stats"].items()
                                                                         if k != "sources"}}
                    mf.write(json.dumps(rec) + "\n")
                    mf.flush()
                    t_prev, wait, last = now, 0.0, rec
                    bar.set_postfix(loss=f"{m['loss']:.3f}", scans_s=f"{rec['scans_per_s']:.2f}")
                bar.update()
                if done % int(pc.checkpoint_every) == 0 or done == total:
                    ckpt.save(done, state, {"step": done, "seed": int(config.seed)}, force=True)
        bar.close()
    return state, last


__all__ = ["pretrain", "Pretraining", "pretraining_for", "loss_terms"]
