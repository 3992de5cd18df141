"""Linear probing of a (pretrained or random) backbone for LiDAR semantic segmentation.

The protocol freezes everything but the final 1x1 classifier, batch-norm statistics included.
With the backbone frozen, its per-point features are a fixed function of each scan, so they are
extracted once (eval-mode MinkUNet) and the classifier is a softmax regression trained on them;
that is the same model as a 1x1 conv head on a frozen network, at a fraction of the cost.
The ignore class (0) is neither trained nor predicted; mIoU is over points (metrics.py).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..common.progress import progress as progress_bar
from ..prepared.cache import PreparedSource
from ..prepared.feature_stats import normalised_features
from .features import backbone_features
from .metrics import confusion_matrix, miou


class FeatureExtractor:
    """Frozen backbone -> per-point features of one scan (jit, one compile per bucket)."""

    def __init__(self, model_cfg, params, batch_stats):
        self.model_cfg = model_cfg
        self.variables = {"params": params, "batch_stats": batch_stats}

    def point_features(self, points, feats) -> np.ndarray:
        return backbone_features(self.model_cfg, self.variables, points, feats)


def cropped(frames, spec):
    """The probe's scans cropped to probe.max_points_per_scan (0: whole scans), deterministically
    per scan (from the job's seed); the scores are then over the points kept."""
    from ..train.augment import crop_indices

    cap, mode = int(spec.probe.max_points_per_scan), spec.probe.crop
    for k, fr in enumerate(frames):
        keep = crop_indices(fr.points, cap, np.random.default_rng([int(spec.seed), k, 23]), mode)
        if keep is None:
            yield fr
        else:
            yield dataclasses.replace(fr, points=fr.points[keep], features=fr.features[keep],
                                      labels=None if fr.labels is None else fr.labels[keep],
                                      instances=None if fr.instances is None else fr.instances[keep])


def collect(extractor, spec, source: PreparedSource, indices=None, progress=False, desc="features"):
    feats, labels = [], []
    indices = range(len(source)) if indices is None else indices
    stats, names = spec.target.stats, spec.target.in_features
    frames = cropped((source[i] for i in progress_bar(indices, desc=desc, unit="scan", enabled=progress)), spec)
    for i, fr in zip(indices, frames):
        if fr.labels is None:
            raise ValueError(f"{source.dir}: frame {i} has no labels; the probe needs labelled scans")
        feats.append(extractor.point_features(fr.points, normalised_features(fr, stats, names)))
        labels.append(fr.labels)
    return feats, labels


@dataclasses.dataclass(frozen=True)
class ProbeSpec:
    """The classifier's training: Adam at `lr` on random minibatches of `batch` points until the
    loss over all training points stops improving (checked every `check_every` steps, stopped
    after `patience` checks without a relative gain of `tolerance` over the best), or `steps`."""
    num_classes: int
    steps: int = 2000
    lr: float = 1e-2
    batch: int = 8192
    check_every: int = 100
    tolerance: float = 1e-3
    patience: int = 2
    ignore_index: int = 0

    @classmethod
    def from_config(cls, pc, num_classes: int) -> "ProbeSpec":
        """From config.probe."""
        return cls(int(num_classes), int(pc.steps), float(pc.lr), check_every=int(pc.check_every),
                   tolerance=float(pc.tolerance), patience=int(pc.patience))


def _probe_loss(p, xb, yb, spec: ProbeSpec):
    logits = jnp.where(jnp.arange(spec.num_classes) != spec.ignore_index, xb @ p["w"] + p["b"], -1e9)
    return optax.softmax_cross_entropy_with_integer_labels(logits, yb).mean()


# compiled once per spec and shapes (module level: a probe of every backbone reuses them)
_full_loss = jax.jit(_probe_loss, static_argnames="spec")


@functools.partial(jax.jit, static_argnames="spec")
def _probe_step(p, o, xb, yb, spec: ProbeSpec):
    loss, g = jax.value_and_grad(_probe_loss)(p, xb, yb, spec)
    u, o = optax.adam(spec.lr).update(g, o, p)
    return optax.apply_updates(p, u), o, loss


def train_classifier(feats, labels, spec: ProbeSpec, seed: int = 0):
    """Softmax regression on frozen features (the probe's only trainable layer), trained as
    `spec` says. Returns (params, history of (step, full training loss))."""
    x = np.concatenate(feats)
    y = np.concatenate(labels)
    keep = y != spec.ignore_index
    x, y = x[keep], y[keep]
    if len(y) == 0:
        raise ValueError("no labelled points to train the probe on")
    params = {"w": jnp.zeros((x.shape[1], spec.num_classes)), "b": jnp.zeros((spec.num_classes,))}
    opt = optax.adam(spec.lr).init(params)
    xa, ya = jnp.asarray(x), jnp.asarray(y)
    rng = np.random.default_rng(seed)
    history, best, stale = [], np.inf, 0
    for s in range(1, spec.steps + 1):
        idx = rng.integers(0, len(y), size=min(spec.batch, len(y)))
        params, opt, _ = _probe_step(params, opt, jnp.asarray(x[idx]), jnp.asarray(y[idx]), spec)
        if s % spec.check_every == 0 or s == spec.steps:
            cur = float(_full_loss(params, xa, ya, spec))
            history.append((s, cur))
            stale = 0 if cur < best * (1 - spec.tolerance) else stale + 1
            best = min(best, cur)
            if stale >= spec.patience:
                break
    return params, history


def predict(params, feats, ignore_index=0):
    logits = feats @ np.asarray(params["w"]) + np.asarray(params["b"])
    logits[:, ignore_index] = -np.inf  # the ignore class is never predicted
    return logits.argmax(1)


@dataclasses.dataclass
class Probe:
    """A trained linear probe: the frozen backbone's extractor, the classifier, the train split's
    feature statistics, the number of train scans and the classifier's training-loss history."""
    extractor: FeatureExtractor
    classifier: dict
    stats: dict
    train_frames: int
    history: list

    def predict(self, points, feats) -> np.ndarray:
        return predict(self.classifier, self.extractor.point_features(points, feats))


def fit_probe(spec, params, batch_stats, progress=True, seed=None, indices=None) -> Probe:
    """The probe of one backbone, trained on the train split of the target source (the frames
    `indices`, default all, or the first probe.max_train_frames); the classifier's minibatches
    drawn with `seed` (default the job's)."""
    pc, t = spec.probe, spec.target
    train = t.train
    ex = FeatureExtractor(spec.model, params, batch_stats)
    if indices is None:
        indices = range(min(len(train), int(pc.max_train_frames) or len(train)))
    ftr, ltr = collect(ex, spec, train, indices, progress, "probe features (train)")
    clf, history = train_classifier(ftr, ltr, ProbeSpec.from_config(pc, len(t.class_names)),
                                    int(spec.seed if seed is None else seed))
    return Probe(ex, clf, t.stats, len(ftr), history)


def evaluate_frames(probe: Probe, frames, names, class_names) -> dict:
    """Scores of a probe over `frames`; see evaluate_predictor."""
    return evaluate_predictor(probe.predict, frames, probe.stats, names, class_names)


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


def linear_probe(spec, params, batch_stats, progress=True, seed=None) -> dict:
    """Probe one backbone: train on the train split of the target source, evaluate on its val split."""
    t = spec.target
    probe = fit_probe(spec, params, batch_stats, progress, seed)
    frames = cropped((t.val[i] for i in progress_bar(range(len(t.val)), desc="probe (val)", unit="scan",
                                                     enabled=progress)), spec)
    out = evaluate_frames(probe, frames, t.in_features, t.class_names)
    return {**out, "source": t.name, "train_frames": probe.train_frames, "probe_history": probe.history}
