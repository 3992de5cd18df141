"""Few-shot fine-tuning for LiDAR semantic segmentation (Sec. 5.2): the whole MinkUNet plus a
linear head, cross-entropy + Lovasz-Softmax, the head at a larger learning rate.

`finetune(spec, source, indices, stats, backbone, num_classes, workdir, name)` trains on the
label-fraction subset of the probe source's train split (label_fraction.py) and returns the
model and its trained variables. Batches are a pure function of (seed, step) and the state is
checkpointed with orbax under WORKDIR/finetune/<name>/checkpoints, so a killed run resumes
exactly where it stopped.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import losses
from ..common.fingerprint import flatten
from ..common.prefetch import threaded
from ..models.panoptic_net import PanopticNet
from ..models.segmenter import Segmenter
from ..prepared.cache import PreparedSource
from ..prepared.feature_stats import normalised_features
from ..train.augment import augment_from_config, crop
from ..train.run_steps import LoopSpec, run_steps
from ..train.scans import collate
from ..train.state import TrainState, gradient_step
from .features import apply_eval, init_variables, scan_batch


class SegLoader:
    """Labelled training batches: frames drawn from `indices`, LiDAR augmentation, crop, voxels;
    with `panoptic`, each point's instance id and its offset to its instance's centre too."""

    def __init__(self, spec, source: PreparedSource, indices, stats, panoptic: bool = False):
        if not len(indices):
            raise ValueError(f"{source.dir}: no training frames in the label-fraction subset")
        self.cfg, self.mc, self.src, self.idx, self.stats = spec.finetune, spec.model, source, list(indices), stats
        self.seed, self.names, self.panoptic = int(spec.seed), tuple(spec.model.in_features), panoptic

    def batch(self, step: int):
        fc = self.cfg
        rng = np.random.default_rng([self.seed, int(step), 17])
        pts, feats, labels, insts = [], [], [], []
        for _ in range(int(fc.batch_size)):
            fr = self.src[self.idx[int(rng.integers(len(self.idx)))]]
            if fr.labels is None or (self.panoptic and fr.instances is None):
                raise ValueError(f"{self.src.dir}: frame {fr.sequence}/{fr.index} has no labels"
                                 + (" / instances" if self.panoptic else ""))
            p = augment_from_config(fr.points, rng, fc.augment)
            arrays = dict(p=p, f=normalised_features(fr, self.stats, self.names), y=fr.labels)
            if self.panoptic:
                arrays["i"] = fr.instances
            scan, _ = crop(arrays, int(fc.max_points_per_scan), rng, fc.crop, points=p)
            pts.append(scan["p"])
            feats.append(scan["f"])
            labels.append(scan["y"])
            insts.append(scan.get("i"))
        per = {"labels": labels, **({"instances": insts} if self.panoptic else {})}
        b = collate(pts, feats, self.mc, self.mc.buckets, per, fill={"labels": 0, "instances": 0})[1]
        if self.panoptic:  # offset of each point to the centre (mean x, y) of its instance, as augmented
            off = np.zeros((len(b.labels), 2), np.float32)
            n = 0
            for p, i in zip(pts, insts):
                off[n:n + len(p)] = centre_offsets(p, i)
                n += len(p)
            b = b.replace(centre_offset=off)
        return b

    @staticmethod
    def model_inputs(b) -> tuple:
        return b.point_feats, b.sparse


def centre_offsets(points, instances) -> np.ndarray:
    """(N, 2): centre (mean x, y of the instance's points) minus the point, 0 where instance 0."""
    inst = np.asarray(instances, np.int64)
    ids, inv = np.unique(inst, return_inverse=True)
    sums = np.zeros((len(ids), 2))
    np.add.at(sums, inv, points[:, :2])
    centres = sums / np.bincount(inv, minlength=len(ids))[:, None]
    return np.where((inst > 0)[:, None], centres[inv] - points[:, :2], 0.0).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class FinetuneSpec:
    """What the compiled fine-tuning step depends on besides array shapes."""
    model: Segmenter | PanopticNet
    steps: int
    lr: float
    head_lr_mult: float
    weight_decay: float
    lovasz_weight: float
    offset_weight: float = 0.0   # > 0: the panoptic model, its offset branch's L1 loss on thing points

    @classmethod
    def from_config(cls, spec, num_classes: int, panoptic: bool = False) -> "FinetuneSpec":
        """From a job's DownstreamSpec (its finetune and model blocks)."""
        fc, mc = spec.finetune, spec.model
        net = PanopticNet if panoptic else Segmenter
        return cls(net(mc.arch, float(mc.width), int(num_classes), str(mc.compute_dtype)), int(fc.steps),
                   float(fc.lr), float(fc.head_lr_mult), float(fc.weight_decay), float(fc.lovasz_weight),
                   float(spec.offset_weight) if panoptic else 0.0)

    def optimizer(self):
        """AdamW + cosine decay; the head's learning rate is `head_lr_mult` times the backbone's."""
        steps = max(self.steps, 1)

        def tx(lr):
            return optax.adamw(optax.warmup_cosine_decay_schedule(0.0, lr, max(1, int(0.1 * steps)), steps),
                               weight_decay=self.weight_decay)

        labels = lambda params: {k: ("backbone" if k == "backbone" else "head") for k in params}  # noqa: E731
        return optax.chain(optax.clip_by_global_norm(1.0), optax.multi_transform(
            {"backbone": tx(self.lr), "head": tx(self.lr * self.head_lr_mult)}, labels))


@functools.partial(jax.jit, static_argnames="spec", donate_argnums=0)
def finetune_step(state, b, spec: FinetuneSpec):
    def loss_fn(p):
        out, upd = spec.model.apply({"params": p, "batch_stats": state.batch_stats}, b.point_feats, b.sparse,
                                    train=True, mutable=["batch_stats"])
        logits, offsets = out if spec.offset_weight else (out, None)
        loss = losses.segmentation_loss(logits, b.labels, b.sparse.point_mask, 0, spec.lovasz_weight)
        if spec.offset_weight:  # L1 to the instance centre, over the points of an instance
            on = (b.instances > 0) & b.sparse.point_mask
            l1 = jnp.abs(offsets - b.centre_offset).sum(-1)
            loss = loss + spec.offset_weight * jnp.where(on, l1, 0.0).sum() / jnp.maximum(on.sum(), 1)
        return loss, upd["batch_stats"]

    return gradient_step(state, loss_fn, spec.optimizer())


def finetune_config(spec, backbone, source, indices) -> dict:
    """The flattened config a fine-tuning state depends on, with digests of the starting
    backbone, the label-fraction subset and the prepared items it trains on (its checkpoints'
    fingerprint: a workdir pointed at other data retrains instead of reusing the old model)."""
    flat = flatten({"model": spec.model, "finetune": spec.finetune, "seed": {"seed": spec.seed}})
    for k in ("finetune.log_every", "finetune.checkpoint_every", "model.probe_buckets", "model.maps"):
        flat.pop(k)
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(backbone):
        h.update(np.asarray(leaf).tobytes())
    flat["backbone"] = h.hexdigest()[:16] if backbone is not None else "random_init"
    flat["train_indices"] = hashlib.sha256(np.asarray(list(indices), np.int64).tobytes()).hexdigest()[:16]
    flat["source"], flat["data_digest"] = source.source, source.digest(indices)
    return flat


def finetune(spec, source: PreparedSource, indices, stats, backbone, num_classes: int, workdir, name: str,
             progress: bool = True, stop_after: int | None = None, panoptic: bool = False):
    """Fine-tune `backbone` = (params, batch_stats) or None (random init); returns (model, variables).
    panoptic: the panoptic model (semantic head + offset branch) on instance-labelled scans."""
    step = FinetuneSpec.from_config(spec, num_classes, panoptic)
    loader = SegLoader(spec, source, indices, stats, panoptic)
    parts = {**finetune_config(spec, backbone, source, indices), "num_classes": int(num_classes),
             "panoptic": step.offset_weight}
    variables = train_downstream(spec, step.model, step.optimizer(), functools.partial(finetune_step, spec=step),
                                 loader, backbone, workdir, name, parts, progress, stop_after)
    return step.model, variables


def train_downstream(spec, model, optimizer, step_fn, loader, backbone, workdir, name: str, parts: dict,
                     progress: bool = True, stop_after: int | None = None) -> dict:
    """Every downstream job's training: `model` initialised on the loader's first batch, the
    pretrained backbone (params, batch_stats) put in, `step_fn(state, batch) -> (state, loss)`
    for finetune.steps steps through the one training loop (train/run_steps.py), checkpoints
    under WORKDIR/finetune/<name> fingerprinted by `parts`; batches are built in a thread while
    the device runs the step. Returns the trained variables."""
    fc = spec.finetune
    v = init_variables(jax.random.key(int(spec.seed)), *loader.model_inputs(loader.batch(0)), model=model)
    params, bstats = v["params"], v["batch_stats"]
    if backbone is not None:  # pretrained weights in, a fresh head on top
        params = dict(params, backbone=jax.tree_util.tree_map(jnp.asarray, backbone[0]))
        bstats = dict(bstats, backbone=jax.tree_util.tree_map(jnp.asarray, backbone[1]))
    loop = LoopSpec(f"fine-tuning ({name})", int(fc.steps), int(fc.log_every), int(fc.checkpoint_every), 1,
                    bool(spec.restart), "lower finetune.lr")

    def batches(start, end):
        for s, b in threaded(loader.batch, start, end):
            yield s, b, {}

    state, _ = run_steps(TrainState.create(params, bstats, optimizer), Path(workdir) / "finetune" / name, loop, parts,
                         batches, lambda st, b, logs: _as_metrics(step_fn(st, b)), progress=progress,
                         stop_after=stop_after)
    return state.variables


def _as_metrics(out):
    state, loss = out
    return state, {"loss": loss}


class SegPredictor:
    """Eval-mode fine-tuned model -> per-point class (never the ignore class 0)."""

    def __init__(self, model_cfg, model, variables):
        self.mc, self.model, self.v = model_cfg, model, variables

    def predict(self, points, feats) -> np.ndarray:
        b = scan_batch(self.mc, points, feats)
        logits = np.array(apply_eval(self.v, b.point_feats, b.sparse, model=self.model))[: len(points)]
        logits[:, 0] = -np.inf
        return logits.argmax(1)
