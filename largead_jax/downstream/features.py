"""Backbones on single scans: the jitted init / eval-mode apply of a model (compiled once per
model and capacity class: the flax module is a static argument), the one-scan batch, and the
random-initialised baseline backbone."""
from __future__ import annotations

import functools

import jax
import numpy as np

from ..models.backbones import build_backbone
from ..train.scans import collate


@functools.partial(jax.jit, static_argnames="model")
def init_variables(key, *inputs, model):
    return model.init(key, *inputs, train=True)


@functools.partial(jax.jit, static_argnames="model")
def apply_eval(variables, *inputs, model):
    """model(*inputs, train=False) (point_feats, sparse, ...): frozen batch-norm statistics."""
    return model.apply(variables, *inputs, train=False)


def scan_batch(model_cfg, points, feats):
    """The Batch of one scan (no augmentation), padded to a probe bucket."""
    return collate([points], [feats], model_cfg, model_cfg.probe_buckets)[1]


def backbone(model_cfg):
    return build_backbone(model_cfg.arch, float(model_cfg.width), compute_dtype=str(model_cfg.compute_dtype))


def backbone_features(model_cfg, variables, points, feats) -> np.ndarray:
    """Per-point features (N, C) of one scan through an eval-mode backbone (config.model)."""
    b = scan_batch(model_cfg, points, feats)
    return np.asarray(apply_eval(variables, b.point_feats, b.sparse, model=backbone(model_cfg)))[: len(points)]


def random_backbone(spec, seed: int | None = None):
    """(params, batch_stats) of a randomly initialised backbone (the baseline), drawn with `seed`
    (default the job's); the target's first train scan gives the input shapes."""
    mc = spec.model
    f0 = spec.target.train[0]
    b = scan_batch(mc, f0.points, f0.features[:, :len(mc.in_features)])  # values unused: shapes only
    v = init_variables(jax.random.key(int(spec.seed if seed is None else seed)), b.point_feats, b.sparse,
                       model=backbone(mc))
    return v["params"], v["batch_stats"]


@functools.partial(jax.jit, static_argnames="model")
def _batch_stats_update(variables, point_feats, sparse, model):
    _, upd = model.apply(variables, point_feats, sparse, train=True, mutable=["batch_stats"])
    return upd["batch_stats"]


def reestimate_batch_stats(spec, params, batch_stats, passes: int = 2, max_frames: int = 48):
    """Batch-norm running statistics of a backbone re-estimated on the downstream source's train
    scans (train-mode forward passes, the layers' own momentum): a random-initialised backbone
    otherwise keeps the statistics of its initialisation (mean 0, variance 1), which no input
    has, and the probe of it is a weaker baseline than it needs to be."""
    from ..prepared.feature_stats import normalised_features

    t = spec.target
    src, stats, names = t.train, t.stats, t.in_features
    model = backbone(spec.model)
    for _ in range(passes):
        for i in range(min(len(src), max_frames)):
            f = src[i]
            b = scan_batch(spec.model, f.points, normalised_features(f, stats, names))
            batch_stats = _batch_stats_update({"params": params, "batch_stats": batch_stats}, b.point_feats, b.sparse,
                                              model=model)
    return params, jax.device_get(batch_stats)
