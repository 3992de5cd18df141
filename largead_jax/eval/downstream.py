"""The downstream jobs of the main command: linear probing and few-shot fine-tuning.

    python -m largead_jax.main --config configs/linear_probe.py --workdir DIR
    python -m largead_jax.main --config configs/finetune.py --workdir DIR \
        --config.downstream.checkpoint=PRETRAIN_DIR/checkpoints --config.downstream.label_fraction=1

Each backbone (the named checkpoint, and a random-initialised one when
downstream.compare_random) is trained on the label-fraction subset of the probe source's train
split and evaluated over the points of its val split: a printed table, DIR/eval.json (miou and
per_class_iou of the first backbone, every backbone under "models", the label fraction) and a
BEV of the first val scan per backbone with errors in red (DIR/pictures/prediction_<name>.png).
"""
from __future__ import annotations

import json
from pathlib import Path

from ..data.cache import PreparedSource
from ..data.feature_norm import normalised_features
from ..viz.draw import class_palette
from ..viz.prediction import prediction_bev
from .label_fraction import fraction_subset
from .linear_probe import evaluate_predictor, fit_probe, predict, probe_classes, probe_source, random_backbone


def downstream(config, root, backbones: dict, workdir, job: str, progress: bool = True) -> dict:
    dc = config.downstream
    src_cfg = probe_source(config)
    train, val = PreparedSource(root, "train", src_cfg.name), PreparedSource(root, "val", src_cfg.name)
    idx, frac = fraction_subset(train.items, float(dc.label_fraction), dc.fraction_mode)
    stats, names = train.stats(), tuple(config.model.in_features)
    CLASS_NAMES, _ = probe_classes(config)
    backbones = dict(backbones)
    if dc.compare_random or not backbones:
        backbones.setdefault("random_init", None)
    models = {}
    for name, bb in backbones.items():
        if job == "linear_probe":
            if bb is None:
                bb = random_backbone(config, root)
            ex, clf, _, _ = fit_probe(config, root, bb[0], bb[1], len(CLASS_NAMES), progress, int(config.seed), idx)
            predict_fn = lambda p, f, ex=ex, clf=clf: predict(clf, ex.point_features(p, f))  # noqa: E731
        elif job == "finetune":
            from ..train.finetune import SegPredictor, finetune

            model, variables = finetune(config, train, idx, stats, bb, len(CLASS_NAMES), workdir, name, progress)
            predict_fn = SegPredictor(config, model, variables).predict
        else:
            raise ValueError(f"unknown downstream job {job!r}")
        models[name] = evaluate_predictor(predict_fn, (val[i] for i in range(len(val))), stats, names, CLASS_NAMES)
        f = val[0]
        prediction_bev(f, predict_fn(f.points, normalised_features(f, stats, names)),
                       Path(workdir) / "pictures" / f"prediction_{name}.png", class_palette(len(CLASS_NAMES)))
    first = next(iter(models.values()))
    result = {"job": job, "source": src_cfg.name, "checkpoint": dc.checkpoint, "label_fraction": frac,
              "miou": first["miou"], "per_class_iou": first["per_class_iou"], "models": models}
    (Path(workdir) / "eval.json").write_text(json.dumps(result, indent=1))
    print(format_eval(result))
    return result


def format_eval(result: dict) -> str:
    f = result["label_fraction"]
    lines = [f"{result['job']} on {result['source']}: {f['percent']:g}% labels ({f['frames']} of {f['frames_total']} "
             f"train scans: every {f['k']}-th {'scene' if f['mode'] == 'scenes' else 'scan'}, from the first)"]
    classes = list(next(iter(result["models"].values()))["per_class_iou"])
    lines.append(f"{'model':<14}{'mIoU':>7}" + "".join(f"{c[:9]:>10}" for c in classes))
    for m, r in result["models"].items():
        cells = "".join(f"{'-' if v is None else f'{100 * v:.1f}':>10}" for v in r["per_class_iou"].values())
        lines.append(f"{m:<14}{100 * r['miou']:>7.2f}{cells}")
    return "\n".join(lines)
