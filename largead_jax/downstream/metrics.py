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


def mean_class_accuracy(conf: np.ndarray, ignore_index: int | None = 0) -> tuple[float, np.ndarray]:
    """(mAcc, per-class accuracy): TP / ground-truth points of each class, with the ignore class's
    row and column removed first as in `miou`; NaN (left out of the mean) for a class with no
    ground-truth point."""
    conf = np.asarray(conf)
    if ignore_index is not None:
        keep = [c for c in range(conf.shape[0]) if c != ignore_index]
        conf = conf[np.ix_(keep, keep)]
    gt = conf.sum(1).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        acc = np.where(gt > 0, np.diag(conf) / gt, np.nan)
    return float(np.nanmean(acc)) if np.isfinite(acc).any() else 0.0, acc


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


# ------------------------------------------------------------------------------------ panoptic
def panoptic_scores(pred_sem, pred_inst, gt_sem, gt_inst, num_classes: int, ignore=(0,), things=(),
                    min_points: int = 30) -> dict:
    """Panoptic quality over lists of per-scan point arrays, by the rules of semantic-kitti-api's
    PanopticEval (which the Panoptic-nuScenes evaluation uses):
    - points whose ground truth is in `ignore` are dropped first;
    - per class, segments are the points of that class grouped by instance id (instance ids are
      unique within a scan; stuff points carry 0, so a stuff class's points in a scan are one
      segment), a predicted and a true segment match when their IoU > 0.5 (a TP, adding its IoU);
      unmatched segments count as FP / FN only when they have at least `min_points` points;
    - per class SQ = sum IoU / TP, RQ = TP / (TP + FP/2 + FN/2), PQ = SQ * RQ; the scores are
      means over every class but `ignore` (a class that never occurs counts as 0, as there);
    - mIoU from the semantic confusion with ignored ground truth removed (a prediction of an
      ignored class stays a miss); PQ_dagger takes each stuff class's IoU in place of its PQ.
    Returns PQ, PQ_dagger, SQ, RQ, mIoU (fractions) and per_class {class: {PQ, SQ, RQ, IoU, TP,
    FP, FN}}."""
    scans = list(zip(pred_sem, pred_inst, gt_sem, gt_inst))
    include = [c for c in range(num_classes) if c not in set(ignore)]
    things = set(int(t) for t in things)
    tp, fp, fn, iou_sum = (np.zeros(num_classes, np.float64) for _ in range(4))
    conf = np.zeros((num_classes, num_classes), np.int64)  # rows prediction, columns ground truth
    for k, (ps, pi, gs, gi) in enumerate(scans):
        ps, pi, gs, gi = (np.asarray(a).astype(np.int64).ravel() for a in (ps, pi, gs, gi))
        if not (len(ps) == len(pi) == len(gs) == len(gi)):
            raise ValueError(f"scan {k}: arrays of {len(ps)}, {len(pi)}, {len(gs)}, {len(gi)} points")
        for name, a in (("pred_sem", ps), ("gt_sem", gs)):
            if len(a) and (a.min() < 0 or a.max() >= num_classes):
                raise ValueError(f"scan {k}: {name} has class {int(a.max() if a.max() >= num_classes else a.min())} "
                                 f"outside [0, {num_classes})")
        for name, sem, inst in (("gt_inst", gs, gi), ("pred_inst", ps, pi)):
            stuff = ~np.isin(sem, list(things)) & ~np.isin(sem, list(ignore))
            if (inst[stuff] != 0).any():
                raise ValueError(f"scan {k}: {name} gives instance ids to stuff points (stuff carries 0)")
            if (inst < 0).any():
                raise ValueError(f"scan {k}: {name} has negative instance ids")
        np.add.at(conf, (ps, gs), 1)
        keep = ~np.isin(gs, list(ignore))
        ps, pi, gs, gi = ps[keep], pi[keep] + 1, gs[keep], gi[keep] + 1  # ids > 0: 1 = a stuff segment
        for c in include:
            x = np.where(ps == c, pi, 0)
            y = np.where(gs == c, gi, 0)
            up, cp = np.unique(x[x > 0], return_counts=True)
            ug, cg = np.unique(y[y > 0], return_counts=True)
            both = (x > 0) & (y > 0)
            off = int(up.max(initial=0)) + 1  # pair ids: prediction + off * truth, unique per pair
            combo, inter = np.unique(x[both] + off * y[both], return_counts=True)
            g_ids, p_ids = combo // off, combo % off
            g_area = cg[np.searchsorted(ug, g_ids)]
            p_area = cp[np.searchsorted(up, p_ids)]
            ious = inter / (g_area + p_area - inter)
            hit = ious > 0.5
            tp[c] += hit.sum()
            iou_sum[c] += ious[hit].sum()
            mg = np.isin(ug, g_ids[hit])
            mp = np.isin(up, p_ids[hit])
            fn[c] += ((cg >= min_points) & ~mg).sum()
            fp[c] += ((cp >= min_points) & ~mp).sum()
    eps = 1e-15
    sq = iou_sum / np.maximum(tp, eps)
    rq = tp / np.maximum(tp + 0.5 * fp + 0.5 * fn, eps)
    pq = sq * rq
    conf[:, list(ignore)] = 0
    ctp = np.diag(conf).astype(np.float64)
    iou = ctp / np.maximum(ctp + (conf.sum(1) - ctp) + (conf.sum(0) - ctp), eps)
    inc = np.array(include)
    dagger = np.array([pq[c] if c in things else iou[c] for c in include])
    per = {int(c): {"PQ": float(pq[c]), "SQ": float(sq[c]), "RQ": float(rq[c]), "IoU": float(iou[c]),
                    "TP": int(tp[c]), "FP": int(fp[c]), "FN": int(fn[c])} for c in include}
    return {"PQ": float(pq[inc].mean()), "PQ_dagger": float(dagger.mean()), "SQ": float(sq[inc].mean()),
            "RQ": float(rq[inc].mean()), "mIoU": float(iou[inc].mean()), "per_class": per}


# ----------------------------------------------------------------------------------- detection
_TP_METRICS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
# a diagnostic beside the devkit's: the heading error with period pi for every class (a car
# predicted back to front counts 0), reported as mAOE_pi and not part of NDS
_CURVES = _TP_METRICS + ("orient_err_pi",)
_N_RECALL = 101  # recall points the curves are interpolated at


def _box(b, what: str, k: int, with_score: bool):
    try:
        c, s = np.asarray(b["center"], np.float64), np.asarray(b["size"], np.float64)
        v, yaw = np.asarray(b.get("velocity", (np.nan, np.nan)), np.float64), float(b["yaw"])
        out = {"sample": str(b["sample"]), "name": str(b["name"]), "center": c, "size": s, "yaw": yaw,
               "velocity": v, "attribute": b.get("attribute", "")}
        if with_score:
            out["score"] = float(b["score"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{what}[{k}]: a box needs sample, name, center (3,), size (3,), yaw{', score' * with_score}"
                         f" ({type(e).__name__}: {e})") from None
    if c.shape != (3,) or s.shape != (3,) or v.shape != (2,):
        raise ValueError(f"{what}[{k}]: center {c.shape}, size {s.shape}, velocity {v.shape}; expected (3,), (3,), (2,)")
    if not (np.isfinite(c).all() and np.isfinite(s).all() and np.isfinite(yaw)) or (s <= 0).any():
        raise ValueError(f"{what}[{k}]: non-finite values or a size <= 0 ({b})")
    if with_score and not np.isfinite(out["score"]):
        raise ValueError(f"{what}[{k}]: score {out['score']} is not finite")
    return out


def _cummean(x):
    """Running mean ignoring NaNs; all NaN -> ones (the devkit's cummean)."""
    if np.isnan(x).all():
        return np.ones(len(x))
    s, n = np.nancumsum(x.astype(np.float64)), np.cumsum(~np.isnan(x))
    return np.divide(s, n, out=np.zeros_like(s), where=n != 0)


def _angle_diff(x, y, period):
    d = (x - y + period / 2) % period - period / 2
    return d - 2 * np.pi if d > np.pi else d


def _accumulate(gt_by_sample, preds, name, dist_th):
    """The class's precision / confidence / TP-error curves at one matching threshold (the
    devkit's accumulate): greedy matching by centre distance in score order, interpolated at
    101 recall points, each TP error's running mean re-sampled on the confidences."""
    npos = sum(1 for boxes in gt_by_sample.values() for g in boxes if g["name"] == name)
    none = {"precision": np.zeros(_N_RECALL), "confidence": np.zeros(_N_RECALL),
            **{m: np.ones(_N_RECALL) for m in _CURVES}}
    if npos == 0:
        return none
    mine = [p for p in preds if p["name"] == name]
    order = sorted(range(len(mine)), key=lambda i: (mine[i]["score"], i))[::-1]
    taken, tp, fp, conf = set(), [], [], []
    errs = {m: [] for m in _CURVES}
    errs["conf"] = []
    for i in order:
        p = mine[i]
        best, match = np.inf, None
        for j, g in enumerate(gt_by_sample.get(p["sample"], [])):
            if g["name"] == name and (p["sample"], j) not in taken:
                d = float(np.linalg.norm(g["center"][:2] - p["center"][:2]))
                if d < best:
                    best, match = d, j
        if best < dist_th:
            taken.add((p["sample"], match))
            g = gt_by_sample[p["sample"]][match]
            tp.append(1)
            fp.append(0)
            inter = np.prod(np.minimum(g["size"], p["size"]))
            errs["trans_err"].append(best)
            errs["vel_err"].append(float(np.linalg.norm(g["velocity"] - p["velocity"])))
            errs["scale_err"].append(1 - inter / (np.prod(g["size"]) + np.prod(p["size"]) - inter))
            period = np.pi if name == "barrier" else 2 * np.pi
            errs["orient_err"].append(abs(_angle_diff(g["yaw"], p["yaw"], period)))
            errs["orient_err_pi"].append(abs(_angle_diff(g["yaw"], p["yaw"], np.pi)))
            errs["attr_err"].append(np.nan if g["attribute"] == "" else 1.0 - float(g["attribute"] == p["attribute"]))
            errs["conf"].append(p["score"])
        else:
            tp.append(0)
            fp.append(1)
        conf.append(p["score"])
    if not errs["trans_err"]:
        return none
    tp, fp = np.cumsum(tp).astype(np.float64), np.cumsum(fp).astype(np.float64)
    prec, rec = tp / (fp + tp), tp / float(npos)
    grid = np.linspace(0, 1, _N_RECALL)
    prec = np.interp(grid, rec, prec, right=0)
    conf = np.interp(grid, rec, np.array(conf), right=0)
    out = {"precision": prec, "confidence": conf}
    mconf = np.array(errs["conf"])
    for m in _CURVES:
        out[m] = np.interp(conf[::-1], mconf[::-1], _cummean(np.array(errs[m]))[::-1])[::-1]
    return out


def _ap(curve, min_recall, min_precision):
    prec = curve["precision"][round(100 * min_recall) + 1:] - min_precision  # the min-recall bin excluded
    return float(np.mean(np.maximum(prec, 0.0))) / (1.0 - min_precision)


def _tp(curve, min_recall, metric):
    first = round(100 * min_recall) + 1
    nz = np.nonzero(curve["confidence"])[0]
    last = int(nz[-1]) if len(nz) else 0  # the index of the highest recall reached
    return 1.0 if last < first else float(np.mean(curve[metric][first:last + 1]))


def detection_scores(gt, pred, class_names, dist_ths=(0.5, 1.0, 2.0, 4.0), min_recall=0.1, min_precision=0.1,
                     dist_th_tp=2.0) -> dict:
    """nuScenes detection metrics, by the rules of nuscenes-devkit 1.2 (accumulate, calc_ap,
    calc_tp, DetectionMetrics), without depending on it.

    gt / pred: lists of dicts with sample (str), name (str), center (3,), size (3,) as w, l, h,
    yaw (radians about z), velocity (2,), optional attribute; pred also score. The boxes are taken
    as given (the devkit's range and no-points filters are the caller's). Returns mAP, NDS, AP
    (class -> threshold -> AP), tp_errors (class -> error, at `dist_th_tp`) and their means mATE,
    mASE, mAOE, mAVE, mAAE: AP averages the 101-point interpolated precision above min_recall,
    less min_precision, clipped at 0; a TP error is its running mean between min_recall and the
    highest recall reached (1 when the class never passes min_recall; NaN, skipped in the means,
    for the devkit's undefined pairs: traffic_cone's attribute, velocity and orientation,
    barrier's attribute and velocity); NDS = (5 mAP + sum of max(0, 1 - mTP)) / 10."""
    names = tuple(class_names)
    G = [_box(b, "gt", k, False) for k, b in enumerate(gt)]
    P = [_box(b, "pred", k, True) for k, b in enumerate(pred)]
    unknown = sorted({b["name"] for b in G + P} - set(names))
    if unknown:
        raise ValueError(f"boxes of unknown classes {unknown}; class_names are {list(names)}")
    by_sample: dict = {}
    for g in G:
        by_sample.setdefault(g["sample"], []).append(g)
    ap = {n: {float(d): _ap(_accumulate(by_sample, P, n, d), min_recall, min_precision) for d in dist_ths}
          for n in names}
    tp_err = {}
    for n in names:
        curve = _accumulate(by_sample, P, n, dist_th_tp)
        tp_err[n] = {}
        for m in _CURVES:
            undefined = (n == "traffic_cone" and m in ("attr_err", "vel_err", "orient_err", "orient_err_pi")) or \
                (n == "barrier" and m in ("attr_err", "vel_err"))
            tp_err[n][m] = float("nan") if undefined else _tp(curve, min_recall, m)
    mean_ap = float(np.mean([np.mean(list(v.values())) for v in ap.values()]))
    means = {}
    for m, key in zip(_TP_METRICS, ("mATE", "mASE", "mAOE", "mAVE", "mAAE")):
        vals = np.array([tp_err[n][m] for n in names])
        means[key] = float(np.nanmean(vals)) if np.isfinite(vals).any() else float("nan")
    scores = [max(0.0, 1.0 - v) if np.isfinite(v) else 0.0 for v in means.values()]
    nds = (5.0 * mean_ap + float(np.sum(scores))) / 10.0
    pi = np.array([tp_err[n]["orient_err_pi"] for n in names])
    means["mAOE_pi"] = float(np.nanmean(pi)) if np.isfinite(pi).any() else float("nan")   # diagnostic only
    return {"mAP": mean_ap, "NDS": nds, "AP": ap, "tp_errors": tp_err, **means}
