"""Panoptic LiDAR segmentation after pretraining (Table "panoptic"): the backbone fine-tuned with
a semantic head and an instance branch (models/panoptic_net.py), scored by PQ, PQ-dagger, RQ and
SQ (metrics.panoptic_scores, the semantic-kitti-api rules).

    python -m largead_jax.main --config configs/panoptic.py --workdir DIR \
        --config.downstream.checkpoint=PRETRAIN_DIR/checkpoints

Instances: the points predicted as a thing class are moved by their predicted offsets towards
their instance's centre; per predicted class, the shifted points are binned into cluster_cell
cells of the ground plane and 8-connected occupied cells form one instance (scipy.ndimage.label:
vectorised, deterministic, no loop over points). The grouping follows the centre-offset
branches of Panoptic-PolarNet and DS-Net; connected components stand in for their heatmap peaks
and dynamic shifting, which need tuning a small embedded dataset cannot support.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..common.files import write_result
from ..data.sources import is_synthetic
from ..prepared.feature_stats import normalised_features
from .features import apply_eval, scan_batch
from .finetune import finetune
from .label_fraction import fraction_subset
from .metrics import panoptic_scores


# The smallest unmatched segment that counts as a false positive / negative, per protocol:
# Panoptic-nuScenes' evaluate.py (--min_inst_points 15) and semantic-kitti-api's
# evaluate_panoptic.py (50, also the evaluator of the other KITTI-format sets and of Waymo's
# scans here); the embedded scenes, far sparser than either, take 30. panoptic.min_points > 0
# overrides the rule.
MIN_POINTS = {"nuscenes": 15}
MIN_POINTS_DEFAULT, MIN_POINTS_EMBEDDED = 50, 30


def min_points_rule(source: str, configured: int) -> tuple[int, str]:
    """(the minimum segment size for PQ on `source`, where it comes from)."""
    if configured > 0:
        return configured, "panoptic.min_points"
    if is_synthetic(source):
        return MIN_POINTS_EMBEDDED, "embedded scenes (this project's choice)"
    if source in MIN_POINTS:
        return MIN_POINTS[source], "Panoptic-nuScenes evaluate.py --min_inst_points"
    return MIN_POINTS_DEFAULT, "semantic-kitti-api evaluate_panoptic.py"


def cluster_instances(points, sem, offsets, things, cell: float) -> np.ndarray:
    """(N,) int32 instance ids (0 for stuff): per thing class, connected components of the
    occupied cell x cell bird's-eye-view cells of the shifted points; ids unique in the scan."""
    inst = np.zeros(len(points), np.int32)
    shifted = points[:, :2] + offsets
    nxt = 1
    for c in things:
        m = np.flatnonzero(sem == c)
        if not len(m):
            continue
        ij = np.floor(shifted[m] / cell).astype(np.int64)
        ij -= ij.min(0)
        grid = np.zeros(ij.max(0) + 1, bool)
        grid[ij[:, 0], ij[:, 1]] = True
        comp, n = ndimage.label(grid, structure=np.ones((3, 3), bool))
        inst[m] = comp[ij[:, 0], ij[:, 1]] + nxt - 1
        nxt += n
    return inst


class PanopticPredictor:
    """Eval-mode panoptic model -> (class per point, never the ignore class; instance per point)."""

    def __init__(self, config, model, variables, things):
        self.mc, self.model, self.v, self.things = config.model, model, variables, tuple(things)
        self.cell = float(config.panoptic.cluster_cell)

    def predict(self, points, feats):
        b = scan_batch(self.mc, points, feats)
        logits, offsets = apply_eval(self.v, b.point_feats, b.sparse, model=self.model)
        logits = np.array(logits)[: len(points)]
        logits[:, 0] = -np.inf
        sem = logits.argmax(1)
        return sem, cluster_instances(points, sem, np.asarray(offsets)[: len(points)], self.things, self.cell)


def panoptic(config, spec, backbones: dict, workdir, progress: bool = True) -> tuple[dict, dict]:
    """Fine-tune each backbone of the job's roster at each of panoptic.fractions of the target
    source's train split; score on its val split. Returns (result as written to
    DIR/eval.json, model name -> (class, instance) predictions of the first val scan)."""
    dc, pc = config.downstream, config.panoptic
    t = spec.target
    train, val, stats, names, class_names, things = t.train, t.val, t.stats, t.in_features, t.class_names, t.things
    min_points, min_points_from = min_points_rule(t.name, int(pc.min_points))
    models, first_scan = {}, {}
    f0 = val[0]
    for frac in pc.fractions:
        idx, rec = fraction_subset(train.items, float(frac), dc.fraction_mode)
        for name, bb in backbones.items():
            key = f"{name}@{frac:g}%"
            model, variables = finetune(spec, train, idx, stats, bb, len(class_names), workdir,
                                        f"panoptic_{name}_{frac:g}", progress, panoptic=True)
            pred = PanopticPredictor(config, model, variables, things)
            ps, pi, gs, gi = [], [], [], []
            for i in range(len(val)):
                f = val[i]
                if f.labels is None or f.instances is None:
                    raise ValueError(f"{val.dir}: frame {f.item} has no labels / instances; panoptic scoring needs both")
                s, inst = pred.predict(f.points, normalised_features(f, stats, names))
                ps.append(s)
                pi.append(inst)
                gs.append(f.labels)
                gi.append(np.where(np.isin(f.labels, things), f.instances, 0))
            r = panoptic_scores(ps, pi, gs, gi, len(class_names), (0,), things, min_points)
            r["per_class"] = {class_names[c]: v for c, v in r["per_class"].items()}
            models[key] = {**r, "label_fraction": rec}
            if name not in first_scan:
                first_scan[name] = pred.predict(f0.points, normalised_features(f0, stats, names))
    first = next(iter(models.values()))
    result = {"job": "panoptic", "source": t.name, "checkpoint": dc.checkpoint, "things": list(things),
              "min_points": min_points, "min_points_from": min_points_from,
              **{k: first[k] for k in ("PQ", "PQ_dagger", "SQ", "RQ", "mIoU")}, "models": models}
    write_result(workdir, result)
    print(format_panoptic(result))
    return result, first_scan


def format_panoptic(result: dict) -> str:
    lines = [f"panoptic segmentation on {result['source']} val", f"{'model':<22}{'PQ':>7}{'PQ†':>7}{'RQ':>7}{'SQ':>7}"
                                                                 f"{'mIoU':>7}"]
    for m, r in result["models"].items():
        lines.append(f"{m:<22}" + "".join(f"{100 * r[k]:>7.2f}" for k in ("PQ", "PQ_dagger", "RQ", "SQ", "mIoU")))
    return "\n".join(lines)
