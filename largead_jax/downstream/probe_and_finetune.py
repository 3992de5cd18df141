"""The downstream jobs of the main command: linear probing and few-shot fine-tuning.

    python -m largead_jax.main --config configs/linear_probe.py --workdir DIR
    python -m largead_jax.main --config configs/finetune.py --workdir DIR \
        --config.downstream.checkpoint=PRETRAIN_DIR/checkpoints --config.downstream.label_fraction=1

Each backbone (the named checkpoint, and a random-initialised one when
downstream.compare_random) is trained on the label-fraction subset of the probe source's train
split and evaluated over the points of its val split: a printed table and DIR/eval.json (miou
and per_class_iou of the first backbone, every backbone under "models", the label fraction).
The predictions of the first val scan come back with the scores, for the pictures main draws.
"""
from __future__ import annotations

from ..common.files import write_result
from ..prepared.feature_stats import normalised_features
from .features import random_backbone
from .label_fraction import fraction_subset
from .probe import evaluate_predictor, fit_probe

JOBS = ("linear_probe", "finetune")


def downstream(config, spec, backbones: dict, workdir, job: str, progress: bool = True) -> tuple[dict, dict]:
    """backbones: the job's roster (name -> (params, batch_stats) or None: random init).
    Returns (result as written to eval.json, model name -> predicted classes of the first val scan)."""
    if job not in JOBS:
        raise ValueError(f"unknown downstream job {job!r}; choose from {JOBS}")
    dc, t = config.downstream, spec.target
    train, val, stats, names, CLASS_NAMES = t.train, t.val, t.stats, t.in_features, t.class_names
    idx, frac = fraction_subset(train.items, float(dc.label_fraction), dc.fraction_mode)
    models, first_scan = {}, {}
    f0 = val[0]
    for name, bb in backbones.items():
        if job == "linear_probe":
            if bb is None:
                bb = random_backbone(spec)
            predict_fn = fit_probe(spec, bb[0], bb[1], progress, indices=idx).predict
        else:
            from .finetune import SegPredictor, finetune

            model, variables = finetune(spec, train, idx, stats, bb, len(CLASS_NAMES), workdir, name, progress)
            predict_fn = SegPredictor(spec.model, model, variables).predict
        models[name] = evaluate_predictor(predict_fn, (val[i] for i in range(len(val))), stats, names, CLASS_NAMES)
        first_scan[name] = predict_fn(f0.points, normalised_features(f0, stats, names))
    first = next(iter(models.values()))
    result = {"job": job, "source": t.name, "checkpoint": dc.checkpoint, "label_fraction": frac,
              "miou": first["miou"], "per_class_iou": first["per_class_iou"], "models": models}
    write_result(workdir, result)
    print(format_eval(result))
    return result, first_scan


def format_eval(result: dict) -> str:
    f = result["label_fraction"]
    lines = [f"{result['job']} on {result['source']}: {f['percent']:g}% labels ({f['frames']} of {f['frames_total']} "
             f"train scans: " + (f"every {f['k']}-th {f['mode'][:-1]}" if f.get("k") else
                                 f"{f['percent_taken']:.1f}% of the {f['mode']}, spread") + ", from the first)"]
    classes = list(next(iter(result["models"].values()))["per_class_iou"])
    lines.append(f"{'model':<14}{'mIoU':>7}" + "".join(f"{c[:9]:>10}" for c in classes))
    for m, r in result["models"].items():
        cells = "".join(f"{'-' if v is None else f'{100 * v:.1f}':>10}" for v in r["per_class_iou"].values())
        lines.append(f"{m:<14}{100 * r['miou']:>7.2f}{cells}")
    return "\n".join(lines)
