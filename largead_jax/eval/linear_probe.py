"""Linear probing of a (pretrained or random) backbone for LiDAR semantic segmentation.

The protocol freezes everything but the final 1x1 classifier, batch-norm statistics included.
With the backbone frozen, its per-point features are a fixed function of each scan, so they are
extracted once (eval-mode MinkUNet) and the classifier is a softmax regression trained on them;
that is the same model as a 1x1 conv head on a frozen network, at a fraction of the cost.
The ignore class (0) is neither trained nor predicted; mIoU is over points (eval/metrics.py).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from ..data.cache import PreparedSource
from ..models.minkunet import MinkUNet
from ..sparse.batch import build_batch
from .metrics import confusion_matrix, miou


def sparse_inputs(mc, points, feats):
    """(point features with the occupancy channel, batch dict) of one scan, padded to a bucket."""
    sb = build_batch([points], levels=mc.levels, grid=mc.grid, voxel_size=tuple(mc.voxel_size),
                     buckets=tuple(mc.probe_buckets))
    f = np.zeros((sb.capacity.points, feats.shape[1] + 1), np.float32)
    f[: len(points), :-1] = feats
    f[: len(points), -1] = 1.0
    return jnp.asarray(f), {k: jnp.asarray(v) for k, v in sb.as_dict().items()}


class FeatureExtractor:
    """Frozen backbone -> per-point features of one scan (jit, one compile per bucket)."""

    def __init__(self, config, params, batch_stats):
        mc = config.model
        self.mc = mc
        self.model = MinkUNet(mc.arch, float(mc.width))
        self.variables = {"params": params, "batch_stats": batch_stats}
        self.fn = jax.jit(lambda v, f, b: self.model.apply(v, f, b, train=False))

    def point_features(self, points, feats) -> np.ndarray:
        f, b = sparse_inputs(self.mc, points, feats)
        return np.asarray(self.fn(self.variables, f, b))[: len(points)]


def random_backbone(config, example_points, example_feats, seed: int):
    """(params, batch_stats) of a randomly initialised backbone (the probe's baseline)."""
    mc = config.model
    f, b = sparse_inputs(mc, example_points, example_feats)
    model = MinkUNet(mc.arch, float(mc.width))
    v = jax.jit(lambda k, f, b: model.init(k, f, b, train=True))(jax.random.key(seed), f, b)
    return v["params"], v["batch_stats"]


def _normalised(frame, stats, names):
    cols = [stats["names"].index(n) for n in names]
    return ((frame.features[:, cols] - np.asarray(stats["mean"])[cols]) / np.asarray(stats["std"])[cols]).astype(np.float32)


def collect(extractor, source: PreparedSource, stats, names, max_frames=None, progress=False, desc="features"):
    feats, labels = [], []
    n = len(source) if max_frames is None else min(len(source), max_frames)
    for i in tqdm(range(n), desc=desc, disable=not progress, unit="scan"):
        fr = source[i]
        if fr.labels is None:
            raise ValueError(f"{source.dir}: frame {i} has no labels; the probe needs labelled scans")
        feats.append(extractor.point_features(fr.points, _normalised(fr, stats, names)))
        labels.append(fr.labels)
    return feats, labels


def train_classifier(feats, labels, num_classes, steps=300, lr=1e-2, batch=8192, seed=0, ignore_index=0):
    """Softmax regression on frozen features (the probe's only trainable layer)."""
    x = np.concatenate(feats)
    y = np.concatenate(labels)
    keep = y != ignore_index
    x, y = x[keep], y[keep]
    if len(y) == 0:
        raise ValueError("no labelled points to train the probe on")
    d = x.shape[1]
    params = {"w": jnp.zeros((d, num_classes)), "b": jnp.zeros((num_classes,))}
    tx = optax.adam(lr)
    opt = tx.init(params)
    valid = jnp.arange(num_classes) != ignore_index

    def loss_fn(p, xb, yb):
        logits = jnp.where(valid, xb @ p["w"] + p["b"], -1e9)
        return optax.softmax_cross_entropy_with_integer_labels(logits, yb).mean()

    @jax.jit
    def step(p, o, xb, yb):
        loss, g = jax.value_and_grad(loss_fn)(p, xb, yb)
        u, o = tx.update(g, o, p)
        return optax.apply_updates(p, u), o, loss

    rng = np.random.default_rng(seed)
    for _ in range(steps):
        idx = rng.integers(0, len(y), size=min(batch, len(y)))
        params, opt, _ = step(params, opt, jnp.asarray(x[idx]), jnp.asarray(y[idx]))
    return params


def predict(params, feats, ignore_index=0):
    logits = feats @ np.asarray(params["w"]) + np.asarray(params["b"])
    logits[:, ignore_index] = -np.inf  # the ignore class is never predicted
    return logits.argmax(1)


def linear_probe(config, root, params, batch_stats, class_names, progress=True, seed=0) -> dict:
    """Probe one backbone: train on the train split of the first source, evaluate on its val split."""
    pc = config.probe
    src_cfg = config.data.sources[pc.source] if pc.source else next(iter(config.data.sources.values()))
    train = PreparedSource(root, "train", src_cfg.name)
    val = PreparedSource(root, "val", src_cfg.name)
    stats = train.stats()
    ex = FeatureExtractor(config, params, batch_stats)
    names = tuple(config.model.in_features)
    ftr, ltr = collect(ex, train, stats, names, pc.get("max_train_frames") or None, progress, "probe features (train)")
    clf = train_classifier(ftr, ltr, len(class_names), int(pc.steps), float(pc.lr), seed=seed)
    fva, lva = collect(ex, val, stats, names, None, progress, "probe features (val)")
    conf = sum(confusion_matrix(predict(clf, f), l, len(class_names)) for f, l in zip(fva, lva))
    m, iou = miou(conf, ignore_index=0)
    return {"miou": m, "per_class_iou": {n: (None if np.isnan(v) else float(v)) for n, v in zip(class_names[1:], iou)},
            "source": src_cfg.name, "train_frames": len(ftr), "val_frames": len(fva), "val_points": int(conf.sum())}
