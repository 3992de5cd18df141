"""Zero-shot LiDAR segmentation by OpenScene's 3D distillation (Peng et al., CVPR 2023; the
LargeAD paper's Table "zero-shot"), with the backbone started from a LargeAD checkpoint or at
random.

1. A frozen language-aligned 2D teacher (language_teacher.py: CLIP, or its simulation on the
   embedded scenes) gives every train point seen by a camera a feature in the joint
   image-text space (the mean over the cameras that see it).
2. 3D distillation: the MinkUNet plus a linear head to the teacher's dimension is trained with
   loss 1 - cos(f3d, f2d) over those points; no label is read. The schedule is finetune.*.
3. Inference: each val point's 3D feature against the text embeddings of the prompts ("a {} in
   a scene"), the nearest class by cosine. Every point gets a prediction, seen by a camera or
   not: the 3D network needs no image at test time.
Scores: mIoU and mAcc (mean class accuracy) over the source's classes, ignore label excluded;
beside them the teacher's own zero-shot accuracy, on the val points it sees and (simulated
teacher) on the rendered pixels. Teacher features are computed once per frame and kept under
WORKDIR/zeroshot/teacher_<digest>/ (float16), so re-runs and resumed runs reuse them.
"""
from __future__ import annotations

import functools
import hashlib
import io
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..common.files import atomic_write_bytes
from ..common.progress import progress as progress_bar
from ..common.files import write_result
from ..models.segmenter import Segmenter
from ..prepared.cache import PreparedSource
from ..prepared.feature_stats import normalised_features
from ..train.augment import augment_from_config, crop
from ..train.scans import collate
from ..train.state import gradient_step
from .features import apply_eval, scan_batch
from .finetune import FinetuneSpec, finetune_config, train_downstream
from .language_teacher import (RULES_VERSION, SIM_BLUR_PX, SIM_CONFUSE_MAX, SIM_DIM, SIM_NOISE, build_language_teacher,
                               prompts)
from .metrics import confusion_matrix, mean_class_accuracy, miou


def teacher_identity(zc) -> dict:
    """What the cached teacher features depend on (config.zeroshot)."""
    if zc.teacher == "simulated":
        return {"teacher": "simulated", "rules_version": RULES_VERSION, "dim": SIM_DIM, "confuse_max": SIM_CONFUSE_MAX,
                "blur_px": SIM_BLUR_PX, "noise": SIM_NOISE}
    p = Path(zc.clip_weights)
    st = p.stat() if p.is_file() else None
    return {"teacher": "clip", "weights": str(p.resolve()), "bytes": st.st_size if st else None,
            "mtime_ns": st.st_mtime_ns if st else None, "activation": zc.clip_activation}


class TeacherFeatures:
    """Per-point teacher features of the frames of one split, computed once and cached."""

    def __init__(self, teacher, source: PreparedSource, cache_dir: Path):
        self.teacher, self.src, self.dir = teacher, source, Path(cache_dir) / source.split
        self.dir.mkdir(parents=True, exist_ok=True)

    def __call__(self, i: int, frame=None) -> tuple[np.ndarray, np.ndarray]:
        """frame: scan i when the caller has read it already (a prepared frame is decompressed once)."""
        fr = self.src[i] if frame is None else frame
        path = self.dir / f"{fr.item}.npz"
        if path.exists():
            with np.load(path) as z:
                feats, seen = z["features"].astype(np.float32), z["seen"]
            if len(seen) == fr.num_points:
                return feats, seen
        feats, seen = self.teacher.point_features(fr)
        buf = io.BytesIO()
        np.savez(buf, features=feats.astype(np.float16), seen=seen)
        atomic_write_bytes(path, buf.getvalue())
        return feats, seen

    def fill(self, indices, progress: bool, desc: str) -> None:
        for i in progress_bar(list(indices), desc=desc, unit="scan", enabled=progress):
            self(i)


class DistillLoader:
    """Distillation batches: train frames drawn by (seed, step), LiDAR augmentation, crop,
    voxels, and each point's teacher feature and whether a camera sees it."""

    def __init__(self, spec, source: PreparedSource, indices, stats, targets: TeacherFeatures, dim: int):
        if not len(indices):
            raise ValueError(f"{source.dir}: no training frames to distil on")
        self.cfg, self.mc, self.src, self.idx, self.stats = spec.finetune, spec.model, source, list(indices), stats
        self.seed, self.names, self.targets, self.dim = int(spec.seed), tuple(spec.model.in_features), targets, dim

    def batch(self, step: int):
        fc = self.cfg
        rng = np.random.default_rng([self.seed, int(step), 29])
        pts, feats, tgts, seen = [], [], [], []
        for _ in range(int(fc.batch_size)):
            i = self.idx[int(rng.integers(len(self.idx)))]
            fr = self.src[i]
            t, s = self.targets(i, fr)
            p = augment_from_config(fr.points, rng, fc.augment)
            arrays = dict(p=p, f=normalised_features(fr, self.stats, self.names), t=t, s=s)
            scan, _ = crop(arrays, int(fc.max_points_per_scan), rng, fc.crop, points=p)
            for out, k in ((pts, "p"), (feats, "f"), (tgts, "t"), (seen, "s")):
                out.append(scan[k])
        b = collate(pts, feats, self.mc, self.mc.buckets)[1]
        P = b.point_feats.shape[0]
        target, mask = np.zeros((P, self.dim), np.float32), np.zeros(P, bool)
        n = sum(len(t) for t in tgts)
        target[:n], mask[:n] = np.concatenate(tgts), np.concatenate(seen)
        return b.replace(point_target=target, target_mask=mask)

    @staticmethod
    def model_inputs(b) -> tuple:
        return b.point_feats, b.sparse


def cosine_distill_loss(pred, target, mask):
    """mean over masked points of 1 - cos(pred, target) (OpenScene's 3D distillation loss)."""
    # rsqrt(|x|^2 + eps), not x / |x|: the norm's gradient is NaN at 0 (padding rows)
    p = pred * jax.lax.rsqrt((pred * pred).sum(-1, keepdims=True) + 1e-12)
    t = target * jax.lax.rsqrt((target * target).sum(-1, keepdims=True) + 1e-12)
    per = 1.0 - (p * t).sum(-1)
    return jnp.where(mask, per, 0.0).sum() / jnp.maximum(mask.sum(), 1)


@functools.partial(jax.jit, static_argnames="spec", donate_argnums=0)
def distill_step(state, b, spec: FinetuneSpec):
    def loss_fn(p):
        out, upd = spec.model.apply({"params": p, "batch_stats": state.batch_stats}, b.point_feats, b.sparse,
                                    train=True, mutable=["batch_stats"])
        return cosine_distill_loss(out, b.point_target, b.target_mask & b.sparse.point_mask), upd["batch_stats"]

    return gradient_step(state, loss_fn, spec.optimizer())


def distill(spec, train: PreparedSource, indices, stats, backbone, targets: TeacherFeatures, dim: int, workdir,
            name: str, identity: dict, progress: bool = True, stop_after: int | None = None):
    """Distil the teacher into `backbone` (params, batch_stats) or a random-init one; (model, variables)."""
    fc, mc = spec.finetune, spec.model
    step = FinetuneSpec(Segmenter(mc.arch, float(mc.width), int(dim), str(mc.compute_dtype)), int(fc.steps),
                        float(fc.lr), float(fc.head_lr_mult), float(fc.weight_decay), 0.0)
    loader = DistillLoader(spec, train, indices, stats, targets, dim)
    parts = {**finetune_config(spec, backbone, train, indices), "zeroshot": json.dumps(identity, sort_keys=True),
             "dim": int(dim)}
    variables = train_downstream(spec, step.model, step.optimizer(), functools.partial(distill_step, spec=step),
                                 loader, backbone, workdir, f"zeroshot_{name}", parts, progress, stop_after)
    return step.model, variables


class ZeroShotPredictor:
    """Eval-mode distilled model -> per-point class: the nearest text embedding by cosine, over
    the evaluated classes (class ids 1..C-1; never the ignore class)."""

    def __init__(self, model_cfg, model, variables, text: np.ndarray):
        self.mc, self.model, self.v, self.text = model_cfg, model, variables, np.asarray(text, np.float32)

    def predict(self, points, feats) -> np.ndarray:
        b = scan_batch(self.mc, points, feats)
        f = np.asarray(apply_eval(self.v, b.point_feats, b.sparse, model=self.model))[: len(points)]
        return nearest_class(f, self.text)


def nearest_class(feats: np.ndarray, text: np.ndarray) -> np.ndarray:
    """Class id (1 + row of `text`) of the largest cosine between each feature and each text embedding."""
    f = feats / np.maximum(np.linalg.norm(feats, axis=1, keepdims=True), 1e-12)
    t = text / np.maximum(np.linalg.norm(text, axis=1, keepdims=True), 1e-12)
    return 1 + (f @ t.T).argmax(1)


def scores(conf: np.ndarray, class_names) -> dict:
    m, iou = miou(conf, ignore_index=0)
    macc, acc = mean_class_accuracy(conf, ignore_index=0)
    named = lambda v: {c: (None if np.isnan(x) else float(x)) for c, x in zip(class_names[1:], v)}  # noqa: E731
    return {"miou": m, "macc": macc, "per_class_iou": named(iou), "per_class_acc": named(acc),
            "points": int(conf[1:].sum())}


def teacher_scores(teacher, val: PreparedSource, targets: TeacherFeatures, text, class_names) -> dict:
    """The teacher's own zero-shot segmentation: on the val points a camera sees, and (when the
    frames carry the renderer's semantic buffers) on the val images' pixels."""
    C = len(class_names)
    pts, pix, has_pixels = np.zeros((C, C), np.int64), np.zeros((C, C), np.int64), True
    for i in range(len(val)):
        fr = val[i]
        f, seen = targets(i, fr)
        if seen.any():
            pts += confusion_matrix(nearest_class(f[seen], text), fr.labels[seen], C)
        for cam in fr.cameras:
            if cam.semantic is None or not hasattr(teacher, "pixel_features"):
                has_pixels = False
                continue
            sem = cam.semantic.ravel()
            on = sem > 0
            pf = teacher.pixel_features(cam, fr.item).reshape(-1, text.shape[1])[on]
            pix += confusion_matrix(nearest_class(pf, text), sem[on], C)
    out = {"val_points_seen": scores(pts, class_names)}
    if has_pixels:
        out["val_pixels"] = scores(pix, class_names)
    return out


def zeroshot(config, spec, backbones: dict, workdir, progress: bool = True) -> tuple[dict, dict]:
    """backbones: the job's roster. Returns (result as written to DIR/eval.json, model name ->
    predicted classes of the first val scan)."""
    zc, dc = config.zeroshot, config.downstream
    t = spec.target
    train, val, stats, feat_names, class_names = t.train, t.val, t.stats, t.in_features, t.class_names
    names = tuple(zc.class_names) or tuple(class_names[1:])
    teacher = build_language_teacher(zc, class_names)
    identity = teacher_identity(zc)
    digest = hashlib.sha256(json.dumps({**identity, "source": train.source}, sort_keys=True).encode()).hexdigest()[:12]
    cache = Path(workdir) / "zeroshot" / f"teacher_{digest}"
    train_t, val_t = TeacherFeatures(teacher, train, cache), TeacherFeatures(teacher, val, cache)
    train_t.fill(range(len(train)), progress, "teacher features (train)")
    val_t.fill(range(len(val)), progress, "teacher features (val)")
    text = teacher.text_embeddings(names, zc.prompt)
    models, first_scan = {}, {}
    f0 = val[0]
    for name, bb in backbones.items():
        model, variables = distill(spec, train, range(len(train)), stats, bb, train_t, teacher.dim, workdir, name,
                                   identity, progress)
        pred = ZeroShotPredictor(spec.model, model, variables, text)
        conf = np.zeros((len(class_names),) * 2, np.int64)
        out_of_view = 0
        for i in progress_bar(range(len(val)), desc=f"zero-shot ({name})", unit="scan", enabled=progress):
            fr = val[i]
            if fr.labels is None:
                raise ValueError(f"{val.dir}: frame {fr.item} has no labels; zero-shot evaluation needs labelled scans")
            conf += confusion_matrix(pred.predict(fr.points, normalised_features(fr, stats, feat_names)), fr.labels,
                                     len(class_names))
            out_of_view += int((~val_t(i, fr)[1] & (fr.labels > 0)).sum())
        models[name] = {**scores(conf, class_names), "val_points_out_of_view": out_of_view}
        first_scan[name] = pred.predict(f0.points, normalised_features(f0, stats, feat_names))
    first = next(iter(models.values()))
    result = {"job": "zeroshot", "source": t.name, "checkpoint": dc.checkpoint,
              "teacher": {**identity, "simulated": bool(teacher.simulated), "dim": int(teacher.dim)},
              "prompt": zc.prompt, "class_names": list(names), "prompts": prompts(names, zc.prompt), "miou": first["miou"], "macc": first["macc"],
              "per_class_iou": first["per_class_iou"], "models": models,
              "teacher_zero_shot": teacher_scores(teacher, val, val_t, text, class_names),
              "distillation": {"steps": int(config.finetune.steps), "train_frames": len(train)}}
    write_result(workdir, result)
    print(format_zeroshot(result))
    return result, first_scan


def format_zeroshot(result: dict) -> str:
    t = result["teacher"]
    lines = [f"zero-shot on {result['source']} val, teacher {t['teacher']}" + (" (a SIMULATION of CLIP)" if t["simulated"]
                                                                                 else "") + f", prompt {result['prompt']!r}"]
    classes = list(result["per_class_iou"])
    lines.append(f"{'model':<22}{'mIoU':>7}{'mAcc':>7}" + "".join(f"{c[:9]:>10}" for c in classes))
    rows = {**{m: r for m, r in result["models"].items()},
            **{f"teacher ({k.split('_')[-1]})": r for k, r in result["teacher_zero_shot"].items()}}
    for m, r in rows.items():
        cells = "".join(f"{'-' if v is None else f'{100 * v:.1f}':>10}" for v in r["per_class_iou"].values())
        lines.append(f"{m:<22}{100 * r['miou']:>7.2f}{100 * r['macc']:>7.2f}{cells}")
    return "\n".join(lines)
