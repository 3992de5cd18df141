"""Few-shot fine-tuning for LiDAR semantic segmentation (Sec. 5.2): the whole MinkUNet plus a
linear head, cross-entropy + Lovasz-Softmax, the head at a larger learning rate.

`finetune(config, root, backbone, workdir, name)` trains on the label-fraction subset of the
probe source's train split (eval/label_fraction.py) and returns the trained variables.
Batches are a pure function of (seed, step) and the state is checkpointed with orbax under
WORKDIR/finetune/<name>/checkpoints, so a killed run resumes exactly where it stopped.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from .. import losses
from ..data.cache import PreparedSource
from ..data.feature_norm import normalised_features
from ..eval.inputs import sparse_inputs
from ..models.jitted import init_and_apply
from ..models.minkunet import MinkUNet
from ..sparse.batch import build_batch, point_features
from .checkpoint import Checkpointer
from .loader import augment_points

log = logging.getLogger(__name__)


class Segmenter(nn.Module):
    """MinkUNet backbone + a linear (1x1) classifier per point."""
    arch: str
    width: float
    num_classes: int

    @nn.compact
    def __call__(self, point_feats, batch, train: bool):
        f = MinkUNet(self.arch, self.width, name="backbone")(point_feats, batch, train)
        return nn.Dense(self.num_classes, name="head")(f)


class SegLoader:
    """Labelled training batches: frames drawn from `indices`, LiDAR augmentation, crop, voxels."""

    def __init__(self, config, source: PreparedSource, indices, stats):
        if not len(indices):
            raise ValueError(f"{source.dir}: no training frames in the label-fraction subset")
        self.cfg, self.mc, self.src, self.idx, self.stats = config.finetune, config.model, source, list(indices), stats
        self.seed, self.names = int(config.seed), tuple(config.model.in_features)

    def batch(self, step: int) -> dict:
        fc, mc = self.cfg, self.mc
        rng = np.random.default_rng([self.seed, int(step), 17])
        pts, feats, labels = [], [], []
        for _ in range(int(fc.batch_size)):
            fr = self.src[self.idx[int(rng.integers(len(self.idx)))]]
            if fr.labels is None:
                raise ValueError(f"{self.src.dir}: frame {fr.sequence}/{fr.index} has no labels")
            p = augment_points(fr.points, rng)
            f, lab = normalised_features(fr, self.stats, self.names), fr.labels
            cap = int(fc.max_points_per_scan)
            if cap and len(p) > cap:
                keep = np.sort(rng.choice(len(p), cap, replace=False))
                p, f, lab = p[keep], f[keep], lab[keep]
            pts.append(p)
            feats.append(f)
            labels.append(lab)
        sb = build_batch(pts, levels=mc.levels, grid=mc.grid, voxel_size=tuple(mc.voxel_size),
                         buckets=tuple(mc.buckets))
        P, n = sb.capacity.points, sum(len(p) for p in pts)
        x = point_features(np.concatenate(feats), P)
        y = np.zeros(P, np.int32)
        y[:n] = np.concatenate(labels)
        return dict(sb.as_dict(), point_feats=x, labels=y)


def make_finetune_optimizer(fc):
    """AdamW + cosine decay; the head's learning rate is `head_lr_mult` times the backbone's."""
    steps = max(int(fc.steps), 1)

    def tx(lr):
        return optax.adamw(optax.warmup_cosine_decay_schedule(0.0, lr, max(1, int(0.1 * steps)), steps),
                           weight_decay=float(fc.weight_decay))

    labels = lambda params: {k: ("head" if k == "head" else "backbone") for k in params}  # noqa: E731
    return optax.chain(optax.clip_by_global_norm(1.0), optax.multi_transform(
        {"backbone": tx(float(fc.lr)), "head": tx(float(fc.lr) * float(fc.head_lr_mult))}, labels))


_STEPS: dict = {}


def _train_step(model, tx, fc):
    """The jitted fine-tuning step, one per (model, optimizer settings) in a process: fine-tuning
    several backbones of one architecture (or resuming) traces it once."""
    key = (model.arch, model.width, model.num_classes, fc.to_json())
    if key in _STEPS:
        return _STEPS[key]

    def step_fn(state, b):
        def loss_fn(p):
            logits, upd = model.apply({"params": p, "batch_stats": state["batch_stats"]}, b["point_feats"], b,
                                      train=True, mutable=["batch_stats"])
            loss = losses.segmentation_loss(logits, b["labels"], b["point_mask"], 0, float(fc.lovasz_weight))
            return loss, upd["batch_stats"]

        (loss, bs), g = jax.value_and_grad(loss_fn, has_aux=True)(state["params"])
        u, opt = tx.update(g, state["opt_state"], state["params"])
        return {"params": optax.apply_updates(state["params"], u), "batch_stats": bs, "opt_state": opt,
                "step": state["step"] + 1}, loss

    _STEPS[key] = jax.jit(step_fn, donate_argnums=0)
    return _STEPS[key]


def finetune(config, source: PreparedSource, indices, stats, backbone, num_classes: int, workdir, name: str,
             progress: bool = True, stop_after: int | None = None):
    """Fine-tune `backbone` = (params, batch_stats) or None (random init); returns variables."""
    fc, mc = config.finetune, config.model
    model = Segmenter(mc.arch, float(mc.width), num_classes)
    loader = SegLoader(config, source, indices, stats)
    first = loader.batch(0)
    v = init_and_apply(model)[0](jax.random.key(int(config.seed)), first["point_feats"], first)
    params, bstats = v["params"], v["batch_stats"]
    if backbone is not None:  # pretrained weights in, a fresh head on top
        params = dict(params, backbone=jax.tree_util.tree_map(jnp.asarray, backbone[0]))
        bstats = dict(bstats, backbone=jax.tree_util.tree_map(jnp.asarray, backbone[1]))
    tx = make_finetune_optimizer(fc)
    state = {"params": params, "batch_stats": bstats, "opt_state": tx.init(params), "step": jnp.zeros((), jnp.int32)}

    step_fn = _train_step(model, tx, fc)
    out = Path(workdir) / "finetune" / name
    out.mkdir(parents=True, exist_ok=True)
    metrics = out / "metrics.jsonl"
    total = int(fc.steps)
    with Checkpointer(out / "checkpoints", int(fc.checkpoint_every), 1) as ck:
        state, _, start = ck.resume(state, metrics)
        end = total if stop_after is None else min(total, start + int(stop_after))
        bar = tqdm(total=total, initial=start, desc=f"finetune ({name})", disable=not progress, unit="step")
        with open(metrics, "a") as mf:
            for s in range(start, end):
                state, loss = step_fn(state, loader.batch(s))
                if (s + 1) % int(fc.log_every) == 0 or s + 1 == end:
                    mf.write(json.dumps({"step": s + 1, "loss": float(loss)}) + "\n")
                    bar.set_postfix(loss=f"{float(loss):.3f}")
                bar.update()
                if (s + 1) % int(fc.checkpoint_every) == 0 or s + 1 == total:
                    ck.save(s + 1, state, {"step": s + 1}, force=True)
        bar.close()
    return model, {"params": state["params"], "batch_stats": state["batch_stats"]}


class SegPredictor:
    """Eval-mode fine-tuned model -> per-point class (never the ignore class 0)."""

    def __init__(self, config, model, variables):
        self.mc, self.model, self.v = config.model, model, variables
        self.fn = init_and_apply(model)[1]

    def predict(self, points, feats) -> np.ndarray:
        f, b = sparse_inputs(self.mc, points, feats)
        logits = np.array(self.fn(self.v, f, b))[: len(points)]
        logits[:, 0] = -np.inf
        return logits.argmax(1)
