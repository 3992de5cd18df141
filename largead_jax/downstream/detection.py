"""3D object detection after pretraining (Table "detection"): CenterPoint on the VoxelNet
backbone (models/centerpoint.py), fine-tuned from the pretrained VoxelNet and from random init at
each of detection.fractions of the train scans, scored by the nuScenes devkit's mAP and NDS
(metrics.detection_scores) on the val scans.

    python -m largead_jax.main --config configs/detection.py --workdir DIR \
        --config.downstream.checkpoint=PRETRAIN_DIR/checkpoints

Detected classes: the source's thing classes (the embedded scenes' car, truck, pedestrian,
bicycle; nuScenes' 10 detection classes), in the class groups of detection.groups (CenterPoint's
six groups on nuScenes: one head per group). Training scans are augmented as a whole
(detection.augment: OpenPCDet's flips of x and y, rotation, scaling and translation; the boxes
and their velocities with them) and not cropped, so that no box is cut. Predictions: the top detection.max_boxes peaks per group above
detection.score_threshold, rotated BEV NMS per group (box_nms.py), at most 500 per scan.
"""
from __future__ import annotations

import dataclasses
import functools
import logging

import jax
import numpy as np

from ..common.files import write_result
from ..data.frame import Boxes
from ..models.centerpoint import CenterPoint, detection_loss
from ..prepared.cache import PreparedSource
from ..prepared.feature_stats import normalised_features
from ..train.scans import collate
from ..train.state import gradient_step
from .attributes import predicted_attribute
from .box_nms import DEVKIT_MAX_BOXES, rotated_nms
from .cbgs import cbgs_indices
from .gt_sampling import SAMPLE_GROUPS, build_database, paste
from .detection_targets import BevGrid, assign_targets, bev_cells, decode
from .features import apply_eval
from .finetune import FinetuneSpec, finetune_config, train_downstream
from .label_fraction import fraction_subset
from .metrics import detection_scores

log = logging.getLogger(__name__)


def class_groups(names: tuple, classes: tuple, groups) -> tuple:
    """Groups of detected classes (source class ids) from detection.groups (lists of class
    names): names the source lacks are dropped, empty groups too, and a detected class in no
    group gets a group of its own."""
    out, seen = [], set()
    for g in groups:
        ids = tuple(c for c in classes if names[c] in tuple(g) and c not in seen)
        if ids:
            out.append(ids)
            seen.update(ids)
    out += [(c,) for c in classes if c not in seen]
    return tuple(out)


def augment_scene(points, boxes: Boxes, rng, aug):
    """Points and boxes under OpenPCDet's nuScenes world augmentation (detection.augment): a
    flip of x and of y (each with probability 1/2), a rotation about z within +-rotation, a
    scaling within `scale` and a translation of N(0, translate_std) per axis. Box headings
    follow their heading vectors, velocities the linear part (scaled, as OpenPCDet scales them)."""
    M = np.eye(3)
    if aug.flip_x and rng.random() < 0.5:
        M = np.diag([-1.0, 1.0, 1.0]) @ M
    if aug.flip_y and rng.random() < 0.5:
        M = np.diag([1.0, -1.0, 1.0]) @ M
    a = rng.uniform(-aug.rotation, aug.rotation) if aug.rotation else 0.0
    c, si = np.cos(a), np.sin(a)
    M = float(rng.uniform(*aug.scale)) * (np.array([[c, -si, 0], [si, c, 0], [0, 0, 1]]) @ M)
    t = rng.normal(0.0, aug.translate_std, 3) if aug.translate_std else np.zeros(3)
    heading = np.stack([np.cos(boxes.yaw), np.sin(boxes.yaw)], 1) @ M[:2, :2].T
    s = float(np.cbrt(abs(np.linalg.det(M))))
    b = Boxes(boxes.center @ M.T + t, boxes.size * s, np.arctan2(heading[:, 1], heading[:, 0]),
              boxes.velocity @ M[:2, :2].T, boxes.cls, boxes.instance, boxes.attribute)
    return (points.astype(np.float64) @ M.T + t).astype(np.float32), b


class DetLoader:
    """Training batches of CenterPoint: whole scans with their boxes, augmented, voxelised on
    the VoxelNet grid, with the targets of every box."""

    def __init__(self, config, class_names, source: PreparedSource, indices, stats, task: "DetTask"):
        if not len(indices):
            raise ValueError(f"{source.dir}: no training frames in the label-fraction subset")
        self.config, self.src, self.idx, self.stats, self.task = config, source, list(indices), stats, task
        self.names = tuple(config.model.in_features)
        self.dropped = 0   # boxes over the max_objects cap, over this loader's batches
        if config.detection.cbgs:   # OpenPCDet's class-balanced resampling of the training scans
            held = []
            for i in self.idx:
                b = source[i].boxes
                held.append([] if b is None else sorted({c for c in task.channel_of(b.cls).tolist() if c >= 0}))
            pick = cbgs_indices(held, range(len(task.channels)), np.random.default_rng([int(config.seed), 31]))
            if len(pick):
                log.info("detection: CBGS resampled %d training scans to %d", len(self.idx), len(pick))
                self.idx = [self.idx[j] for j in pick]
            else:   # fewer listings than classes: every class's share rounds down to no scan
                log.warning("detection: CBGS left no scan of %d (fewer box classes than detected classes); "
                            "training on them as they are", len(self.idx))
        gs = config.detection.gt_sampling
        self.db, self.class_names = {}, tuple(class_names)
        if gs.enabled:   # the database of the labelled scans' boxes (gt_sampling.py)
            self.db = build_database((source[i] for i in sorted(set(self.idx))), self.class_names,
                                     set(task.channels), int(gs.min_points))
            self.groups = {n: SAMPLE_GROUPS.get(n, 2) for n in (self.class_names[c] for c in task.channels)}
            log.info("detection: ground-truth database of %d boxes %s", sum(len(v) for v in self.db.values()),
                     {k: len(v) for k, v in self.db.items()})

    def batch(self, step: int):
        fc, dc = self.config.finetune, self.config.detection
        rng = np.random.default_rng([int(self.config.seed), int(step), 29])
        pts, feats, boxes = [], [], []
        for _ in range(int(fc.batch_size)):
            fr = self.src[self.idx[int(rng.integers(len(self.idx)))]]
            if fr.boxes is None:
                raise ValueError(f"{self.src.dir}: frame {fr.item} has no boxes (prepare a source that gives them: the "
                                 "embedded scenes, or nuscenes with options.boxes=True)")
            if self.db:
                p0, f0, b0 = paste(fr.points, fr.features, fr.boxes, self.db, self.class_names, self.groups, rng)
                fr = dataclasses.replace(fr, points=p0, features=f0, boxes=b0, labels=None, instances=None, cameras=[])
            p, b = augment_scene(fr.points, fr.boxes, rng, dc.augment)
            pts.append(p)
            feats.append(normalised_features(fr, self.stats, self.names))
            boxes.append(b)
        sb, batch = collate(pts, feats, self.config.model, self.config.model.buckets)
        t = self.task
        tg, dropped = assign_targets(boxes, [t.channel_of(b.cls) for b in boxes], t.grid, len(t.channels),
                                     t.group_of, int(dc.max_objects), int(dc.min_radius), float(dc.gaussian_overlap))
        if dropped:
            self.dropped += dropped
            log.warning("detection step %d: %d boxes beyond detection.max_objects=%d per scan left out of the targets "
                        "(%d so far)", step, dropped, int(dc.max_objects), self.dropped)
        return batch.replace(bev_cell=bev_cells(sb, t.grid), **tg)

    @staticmethod
    def model_inputs(b) -> tuple:
        return b.point_feats, b.sparse, b.bev_cell


@dataclasses.dataclass(frozen=True)
class DetTask:
    """The detected classes, their heatmap channels in group order, and the BEV grid."""
    groups: tuple          # of tuples of source class ids
    grid: BevGrid

    @property
    def channels(self) -> tuple:
        return tuple(c for g in self.groups for c in g)

    @property
    def group_of(self) -> np.ndarray:
        return np.array([k for k, g in enumerate(self.groups) for _ in g], np.int32)

    def channel_of(self, cls) -> np.ndarray:
        """Heatmap channel of each source class id, -1 for a class that is not detected."""
        lut = {c: i for i, c in enumerate(self.channels)}
        return np.array([lut.get(int(c), -1) for c in np.asarray(cls)], np.int64)

    def head_groups(self) -> tuple:
        """Each group's heatmap channels (the model's view: 0 .. K-1)."""
        out, k = [], 0
        for g in self.groups:
            out.append(tuple(range(k, k + len(g))))
            k += len(g)
        return tuple(out)


@dataclasses.dataclass(frozen=True)
class DetSpec:
    """What the compiled detection step depends on besides array shapes."""
    model: CenterPoint
    opt: FinetuneSpec           # learning rates and schedule (the backbone / the rest)
    code_weights: tuple
    loc_weight: float


@functools.partial(jax.jit, static_argnames="spec", donate_argnums=0)
def detection_step(state, b, spec: DetSpec):
    def loss_fn(p):
        (hms, regs), upd = spec.model.apply({"params": p, "batch_stats": state.batch_stats}, b.point_feats,
                                            b.sparse, b.bev_cell, train=True, mutable=["batch_stats"])
        loss, _ = detection_loss(hms, regs, b, spec.code_weights, spec.model.groups, spec.loc_weight)
        return loss, upd["batch_stats"]

    return gradient_step(state, loss_fn, spec.opt.optimizer())


def _model(config, task: DetTask, batch_size: int) -> CenterPoint:
    mc = config.model
    return CenterPoint(task.head_groups(), (task.grid.depth, task.grid.ny, task.grid.nx), int(batch_size),
                       float(mc.width), tuple(config.detection.neck), str(mc.compute_dtype),
                       int(config.detection.head))


def train_detector(config, run, source, indices, stats, backbone, task: DetTask, workdir, name: str, progress=True,
                   stop_after=None):
    """Fine-tune CenterPoint from `backbone` (params, batch_stats of a VoxelNet) or None; returns
    variables. run: the job's DownstreamSpec (the fine-tuning's seed, restart rule, fingerprint)."""
    fc, dc = config.finetune, config.detection
    model = _model(config, task, int(fc.batch_size))
    opt = FinetuneSpec(model, int(fc.steps), float(fc.lr), float(fc.head_lr_mult), float(fc.weight_decay), 0.0)
    spec = DetSpec(model, opt, tuple(float(w) for w in dc.code_weights), float(dc.loc_weight))
    parts = {**finetune_config(run, backbone, source, indices), "job": "detection",
             **{f"detection.{k}": str(v) for k, v in dc.items()}, "groups": str(task.groups)}
    loader = DetLoader(config, run.target.class_names, source, indices, stats, task)
    return train_downstream(run, model, opt.optimizer(), functools.partial(detection_step, spec=spec), loader,
                            backbone, workdir, name, parts, progress, stop_after)


class DetPredictor:
    """Eval-mode CenterPoint -> Boxes of one scan (cls = source class id) and their scores."""

    def __init__(self, config, task: DetTask, variables):
        self.config, self.task, self.v = config, task, variables
        self.model = _model(config, task, 1)

    def predict(self, points, feats):
        dc = self.config.detection
        sb, b = collate([points], [feats], self.config.model, self.config.model.probe_buckets)
        hms, regs = apply_eval(self.v, b.point_feats, b.sparse, bev_cells(sb, self.task.grid), model=self.model)
        rows = []
        for (scores, cls, boxes), g in zip(decode(hms, regs, self.task.grid, int(dc.max_boxes)), self.task.groups):
            scores, cls, boxes = (np.asarray(a)[0] for a in (scores, cls, boxes))
            keep = np.flatnonzero(scores >= float(dc.score_threshold))
            if float(dc.nms_iou) > 0 and len(keep):   # per head, over its classes together (OpenPCDet's)
                keep = keep[rotated_nms(boxes[keep], scores[keep], float(dc.nms_iou), int(dc.nms_pre_max),
                                        int(dc.nms_post_max))]
            rows += [(boxes[j], g[int(cls[j])], float(scores[j])) for j in keep]
        rows = sorted(rows, key=lambda r: -r[2])[:DEVKIT_MAX_BOXES]
        if not rows:
            return Boxes(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2)), np.zeros(0),
                         np.zeros(0)), np.zeros(0)
        bx = np.array([r[0] for r in rows])
        return (Boxes(bx[:, :3], bx[:, 3:6], bx[:, 6], bx[:, 7:9], [r[1] for r in rows], np.arange(1, len(rows) + 1)),
                np.array([r[2] for r in rows]))


# the devkit's detection_cvpr_2019 class ranges (m): boxes farther from the sensor are not scored,
# on either side; classes not named here (the embedded cyclist) take 50 m
CLASS_RANGE = {"car": 50, "truck": 50, "bus": 50, "trailer": 50, "construction_vehicle": 50, "pedestrian": 40,
               "motorcycle": 40, "bicycle": 40, "traffic_cone": 30, "barrier": 30}


def box_dicts(sample: str, boxes: Boxes, names, scores=None) -> list:
    """detection_scores' box records of one scan, within their class's range (CLASS_RANGE; the
    devkit measures it from the ego vehicle, here from the sensor, which sits above it). Ground
    truth (scores None) keeps its annotated attribute; a prediction gets OpenPCDet's attribute
    from its class and predicted speed (attributes.py)."""
    out = []
    for j in range(len(boxes)):
        if np.hypot(*boxes.center[j, :2]) > CLASS_RANGE.get(names[int(boxes.cls[j])], 50):
            continue
        name = names[int(boxes.cls[j])]
        d = dict(sample=sample, name=name, center=boxes.center[j], size=boxes.size[j], yaw=float(boxes.yaw[j]),
                 velocity=boxes.velocity[j], attribute=str(boxes.attribute[j]))
        if scores is not None:
            d["score"] = float(scores[j])
            d["attribute"] = predicted_attribute(name, boxes.velocity[j])
        out.append(d)
    return out


def detection(config, spec, backbones: dict, workdir, progress: bool = True) -> tuple[dict, dict]:
    """(result as written to DIR/eval.json, model name -> (predicted Boxes, scores) of the first
    val scan), every backbone of the job's roster at each of detection.fractions."""
    dc = config.downstream
    t = spec.target
    train, val, stats, names, class_names, classes = t.train, t.val, t.stats, t.in_features, t.class_names, t.things
    task = DetTask(class_groups(class_names, classes, config.detection.groups), BevGrid.of(config.model))
    det_names = [class_names[c] for c in task.channels]
    gt = []
    for i in range(len(val)):
        f = val[i]
        if f.boxes is None:
            raise ValueError(f"{val.dir}: frame {f.item} has no boxes; detection scoring needs them")
        keep = task.channel_of(f.boxes.cls) >= 0
        gt += box_dicts(f.item, f.boxes.select(keep), class_names)
    models, first_scan = {}, {}
    f0 = val[0]
    for frac in config.detection.fractions:
        idx, rec = fraction_subset(train.items, float(frac), dc.fraction_mode)
        for name, bb in backbones.items():
            variables = train_detector(config, spec, train, idx, stats, bb, task, workdir, f"detection_{name}_{frac:g}",
                                       progress)
            pred = DetPredictor(config, task, variables)
            pr = []
            for i in range(len(val)):
                f = val[i]
                boxes, scores = pred.predict(f.points, normalised_features(f, stats, names))
                pr += box_dicts(f.item, boxes, class_names, scores)
            r = detection_scores(gt, pr, det_names)
            models[f"{name}@{frac:g}%"] = {**r, "label_fraction": rec, "predictions": len(pr)}
            if name not in first_scan:
                first_scan[name] = pred.predict(f0.points, normalised_features(f0, stats, names))
    first = next(iter(models.values()))
    result = {"job": "detection", "source": t.name, "checkpoint": dc.checkpoint, "classes": det_names,
              "groups": [[class_names[c] for c in g] for g in task.groups], "ground_truth_boxes": len(gt),
              "mAP": first["mAP"], "NDS": first["NDS"], "models": models}
    write_result(workdir, result)
    print(format_detection(result))
    return result, first_scan


def format_detection(result: dict) -> str:
    lines = [f"3D detection on {result['source']} val ({result['ground_truth_boxes']} boxes)",
             f"{'model':<22}{'mAP':>7}{'NDS':>7}{'mATE':>7}{'mASE':>7}{'mAOE':>7}{'mAVE':>7}{'mAAE':>7}"
             f"{'mAOE_pi':>9}"]
    for m, r in result["models"].items():
        lines.append(f"{m:<22}{100 * r['mAP']:>7.2f}{100 * r['NDS']:>7.2f}"
                     + "".join(f"{r[k]:>7.3f}" for k in ("mATE", "mASE", "mAOE", "mAVE", "mAAE"))
                     + f"{r['mAOE_pi']:>9.3f}")
    return "\n".join(lines)
