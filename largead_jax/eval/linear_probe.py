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
from ..data.feature_norm import normalised_features
from ..models.jitted import init_and_apply
from ..models.minkunet import MinkUNet
from .inputs import sparse_inputs
from .metrics import confusion_matrix, miou


class FeatureExtractor:
    """Frozen backbone -> per-point features of one scan (jit, one compile per bucket)."""

    def __init__(self, config, params, batch_stats):
        mc = config.model
        self.mc = mc
        self.variables = {"params": params, "batch_stats": batch_stats}
        self.fn = init_and_apply(MinkUNet(mc.arch, float(mc.width)))[1]

    def point_features(self, points, feats) -> np.ndarray:
        f, b = sparse_inputs(self.mc, points, feats)
        return np.asarray(self.fn(self.variables, f, b))[: len(points)]


def random_backbone(config, root, seed: int | None = None):
    """(params, batch_stats) of a randomly initialised backbone (the probe's baseline), drawn with
    `seed` (default config.seed); the probe source's first train scan gives the input shapes."""
    mc = config.model
    f0 = PreparedSource(root, "train", probe_source(config).name)[0]
    f, b = sparse_inputs(mc, f0.points, f0.features[:, :len(mc.in_features)])  # values unused: shapes only
    init = init_and_apply(MinkUNet(mc.arch, float(mc.width)))[0]
    v = init(jax.random.key(int(config.seed if seed is None else seed)), f, b)
    return v["params"], v["batch_stats"]


def collect(extractor, source: PreparedSource, stats, names, indices=None, progress=False, desc="features"):
    feats, labels = [], []
    indices = range(len(source)) if indices is None else indices
    for i in tqdm(indices, desc=desc, disable=not progress, unit="scan"):
        fr = source[i]
        if fr.labels is None:
            raise ValueError(f"{source.dir}: frame {i} has no labels; the probe needs labelled scans")
        feats.append(extractor.point_features(fr.points, normalised_features(fr, stats, names)))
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


def probe_source(config):
    pc = config.probe
    return config.data.sources[pc.source] if pc.source else next(iter(config.data.sources.values()))


def probe_classes(config) -> tuple[tuple, tuple]:
    """(class names, vehicle classes) of the probe source's label space."""
    from ..data.sources import class_info

    src = probe_source(config)
    return class_info(src.name, src.get("options"))


def fit_probe(config, root, params, batch_stats, num_classes, progress=True, seed=0, indices=None):
    """(extractor, classifier, train stats, number of train frames): the probe of one backbone,
    trained on the train split of the probe source (the frames `indices`, default all, or the
    first probe.max_train_frames)."""
    pc = config.probe
    train = PreparedSource(root, "train", probe_source(config).name)
    stats = train.stats()
    ex = FeatureExtractor(config, params, batch_stats)
    names = tuple(config.model.in_features)
    if indices is None:
        indices = range(min(len(train), int(pc.get("max_train_frames") or len(train))))
    ftr, ltr = collect(ex, train, stats, names, indices, progress, "probe features (train)")
    clf = train_classifier(ftr, ltr, num_classes, int(pc.steps), float(pc.lr), seed=seed)
    return ex, clf, stats, len(ftr)


def evaluate_frames(ex, clf, frames, stats, names, class_names) -> dict:
    """Scores of a probe (extractor + classifier) over `frames`; see evaluate_predictor."""
    return evaluate_predictor(lambda p, f: predict(clf, ex.point_features(p, f)), frames, stats, names, class_names)


def evaluate_predictor(predict_fn, frames, stats, names, class_names) -> dict:
    """Confusion matrix over the points of `frames` (an iterable of labelled Frames) -> scores.
    predict_fn(points, normalised features) -> class per point."""
    conf = np.zeros((len(class_names),) * 2, np.int64)
    n = 0
    for fr in frames:
        if fr.labels is None:
            raise ValueError(f"frame {fr.sequence}/{fr.index} has no labels; evaluation needs labelled scans")
        if fr.num_points:
            conf += confusion_matrix(predict_fn(fr.points, normalised_features(fr, stats, names)), fr.labels,
                                     len(class_names))
        n += 1
    m, iou = miou(conf, ignore_index=0)
    return {"miou": m, "per_class_iou": {c: (None if np.isnan(v) else float(v)) for c, v in zip(class_names[1:], iou)},
            "val_frames": n, "val_points": int(conf.sum())}


def linear_probe(config, root, params, batch_stats, class_names, progress=True, seed=0) -> dict:
    """Probe one backbone: train on the train split of the probe source, evaluate on its val split."""
    src_cfg = probe_source(config)
    ex, clf, stats, n_train = fit_probe(config, root, params, batch_stats, len(class_names), progress, seed)
    val = PreparedSource(root, "val", src_cfg.name)
    frames = (val[i] for i in tqdm(range(len(val)), desc="probe (val)", disable=not progress, unit="scan"))
    out = evaluate_frames(ex, clf, frames, stats, tuple(config.model.in_features), class_names)
    return {**out, "source": src_cfg.name, "train_frames": n_train}
