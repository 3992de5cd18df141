"""Segmentation metrics over points: confusion matrix, per-class IoU, mIoU (ignore class removed)."""
from __future__ import annotations

import numpy as np


def confusion_matrix(pred: np.ndarray, label: np.ndarray, num_classes: int) -> np.ndarray:
    """(C, C) int64 counts, rows = ground truth, columns = prediction; labels outside
    [0, num_classes) are refused."""
    pred, label = np.asarray(pred).ravel(), np.asarray(label).ravel()
    if pred.shape != label.shape:
        raise ValueError(f"{pred.shape[0]} predictions for {label.shape[0]} labels")
    for name, a in (("label", label), ("prediction", pred)):
        if len(a) and (a.min() < 0 or a.max() >= num_classes):
            raise ValueError(f"{name} outside [0, {num_classes}): {a.min()}..{a.max()}")
    return np.bincount(label.astype(np.int64) * num_classes + pred, minlength=num_classes ** 2).reshape(
        num_classes, num_classes)


def iou_per_class(conf: np.ndarray) -> np.ndarray:
    """TP / (TP + FP + FN) per class; NaN for a class absent from both labels and predictions."""
    tp = np.diag(conf).astype(np.float64)
    denom = conf.sum(0) + conf.sum(1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(denom > 0, tp / denom, np.nan)


def miou(conf: np.ndarray, ignore_index: int | None = 0) -> tuple[float, np.ndarray]:
    """(mIoU over the classes present, per-class IoU) with the ignore class removed first:
    points labelled ignore are dropped and the class is left out of the mean."""
    conf = np.asarray(conf)
    if ignore_index is not None:
        keep = [c for c in range(conf.shape[0]) if c != ignore_index]
        conf = conf[np.ix_(keep, keep)]
    iou = iou_per_class(conf)
    return float(np.nanmean(iou)) if np.isfinite(iou).any() else 0.0, iou


# Robo3D's published MinkUNet-18 baseline on nuScenes-C (mIoU %, mean over the three levels).
NUSCENES_C_MINKUNET18 = {"clean": 75.76, "fog": 53.64, "wet_ground": 73.91, "snow": 40.35, "motion_blur": 73.39,
                         "beam_missing": 68.54, "crosstalk": 26.58, "incomplete_echo": 63.83, "cross_sensor": 50.95}


def _levels(v) -> np.ndarray:
    a = np.atleast_1d(np.asarray(v, np.float64))
    if a.ndim != 1 or not len(a) or not np.isfinite(a).all():
        raise ValueError(f"mIoU per level must be a finite number or list, got {v!r}")
    return a


def mce_mrr(per_corruption_miou: dict, clean_miou: float, baseline: dict, scale: float = 100.0) -> dict:
    """Robo3D's scores. per_corruption_miou / baseline: corruption -> mIoU per level (a list) or
    their mean (one number: the formulas only use sums over the levels); in percent by default
    (`scale` = the value of a perfect mIoU).
    CE_i = sum_l (scale - mIoU_il) / sum_l (scale - mIoU_il^baseline), mCE = mean_i CE_i;
    RR_i = mean_l mIoU_il / mIoU_clean, mRR = mean_i RR_i. Both returned in percent."""
    missing = set(per_corruption_miou) - set(baseline)
    if missing:
        raise ValueError(f"baseline has no mIoU for {sorted(missing)}")
    if clean_miou <= 0:
        raise ValueError(f"clean mIoU must be positive, got {clean_miou}")
    ce, rr = {}, {}
    for name, v in per_corruption_miou.items():
        m, b = _levels(v), _levels(baseline[name])
        denom = (scale - b).sum() * len(m) / len(b)   # the same number of levels on both sides
        ce[name] = 100.0 * (scale - m).sum() / denom
        rr[name] = 100.0 * m.mean() / clean_miou
    return {"mCE": float(np.mean(list(ce.values()))), "mRR": float(np.mean(list(rr.values()))), "CE": ce, "RR": rr}
