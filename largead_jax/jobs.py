"""What a job does once its data are prepared: the data report and pictures, then pretraining
(and its linear probe) or the downstream job named by config.job on the backbones it names.
Each downstream job is one function (config, spec, models, workdir) -> (result, first val
scan's predictions) in JOBS, with the pictures drawn from them: `spec` is what the downstream
helpers read of the config (downstream/spec.py), resolved here once, and `models` the backbones
it compares (spec.roster)."""
from __future__ import annotations

from pathlib import Path

import jax

from .common.files import write_result
from .config_check import check_capacities
from .downstream.detection import detection
from .downstream.features import random_backbone, reestimate_batch_stats
from .downstream.panoptic import panoptic
from .downstream.probe import linear_probe
from .downstream.probe_and_finetune import downstream
from .downstream.robustness import robustness
from .downstream.spec import DownstreamSpec
from .downstream.zeroshot import zeroshot
from .models.teachers import teacher_stride
from .prepared.report import data_report, print_report, write_report
from .train.checkpoint import load_backbone
from .train.loop import pretrain
from .viz.job_pictures import (corruption_picture, data_pictures, detection_pictures, instance_pictures,
                               loss_curve_picture, prediction_pictures)


def _robustness(config, spec, models, workdir):
    print(f"corruption panel: {corruption_picture(spec.target, Path(workdir) / 'pictures')}")
    return robustness(config, spec, models, workdir), None


# job -> (run(config, spec, models, workdir) -> (result, first scan), picture(target, first scan, dir),
#         the key of `out` the result goes under)
JOBS = {
    "linear_probe": (lambda c, s, m, w: downstream(c, s, m, w, "linear_probe"), prediction_pictures, "eval"),
    "finetune": (lambda c, s, m, w: downstream(c, s, m, w, "finetune"), prediction_pictures, "eval"),
    "robustness": (_robustness, None, "robustness"),
    "panoptic": (panoptic, instance_pictures, "eval"),
    "detection": (detection, detection_pictures, "eval"),
    "zeroshot": (zeroshot, lambda t, f, d: prediction_pictures(t, f, d, prefix="zeroshot"), "eval"),
}


def after_prepare(config, workdir: Path, root: Path) -> dict:
    check_capacities(config, root)  # before pretraining: a later stage that cannot fit fails now
    report = data_report(root, config, teacher_stride=teacher_stride(config.teacher.name, config.teacher.endpoint))
    write_report(report, workdir / "data_report.json")
    print_report(report)
    data_pictures(config, root, workdir / "pictures")
    print(f"pictures in {workdir / 'pictures'}, report in {workdir / 'data_report.json'}")
    out = {"data": report}
    if config.job == "pretrain":
        state, out["pretrain"] = _pretrain(config, workdir)
        if config.probe.enabled:
            out["eval"] = probe_both(DownstreamSpec.of(config, root), state, workdir)
        return out
    backbones = downstream_backbones(config, workdir, out)
    spec = DownstreamSpec.of(config, root)
    job, picture, key = JOBS[config.job]
    out[key], first_scan = job(config, spec, spec.roster(backbones), workdir)
    if picture is not None:
        picture(spec.target, first_scan, workdir / "pictures")
    return out


def _pretrain(config, workdir):
    state, last = pretrain(config, workdir)
    print(f"pretrained {last.get('step')} steps: loss {last.get('loss', float('nan')):.4f}; "
          f"checkpoints in {workdir / 'checkpoints'}, metrics in {workdir / 'metrics.jsonl'}")
    curves = loss_curve_picture(workdir)
    if curves is not None:
        print(f"loss curves: {curves}")
    return state, last


def downstream_backbones(config, workdir, out: dict) -> dict:
    """name -> (params, batch_stats) of the backbones a downstream job evaluates: the one named by
    config.downstream.checkpoint ("" = pretrain here first, "random" = none besides the
    random-init baseline every job adds)."""
    ck = config.downstream.checkpoint
    if ck == "random":
        return {}
    if ck == "":
        state, out["pretrain"] = _pretrain(config, workdir)
        state = jax.device_get(state)
        return {"pretrained": state.backbone}
    params, stats, meta = load_backbone(ck)
    print(f"backbone from {ck} (step {meta.get('step')})")
    return {"pretrained": (params, stats)}


def probe_both(spec, state, workdir) -> dict:
    """Linear-probe the pretrained backbone and a random one the same way; write eval.json."""
    state = jax.device_get(state)
    pre = linear_probe(spec, *state.backbone)
    rp, rs = random_backbone(spec)
    rnd = linear_probe(spec, rp, rs)
    rnd_bn = linear_probe(spec, *reestimate_batch_stats(spec, rp, rs))
    result = {"miou": pre["miou"], "per_class_iou": pre["per_class_iou"], "pretrained": pre, "random_init": rnd,
              "random_init_bn": rnd_bn}
    write_result(workdir, result)
    print(f"linear probe on {pre['source']} val ({pre['val_points']} points): pretrained mIoU "
          f"{100 * pre['miou']:.2f} | random init {100 * rnd['miou']:.2f} | random init, batch norm re-estimated "
          f"{100 * rnd_bn['miou']:.2f}")
    return result
