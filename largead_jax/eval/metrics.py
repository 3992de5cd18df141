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
