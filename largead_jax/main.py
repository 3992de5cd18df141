"""The main job.

    python -m largead_jax.main --config configs/multisource.py --workdir DIR [--config.a.b=v]

Stages, each skipped when its output is already there (so a re-run resumes):
1. prepare: frames, superpixels and temporal segments of every configured source under DIR/data
   (embedded procedural scenes by default; nothing needs downloading);
2. report: superpixel / superpoint statistics per source and kind (DIR/data_report.json);
3. pretrain: image-to-LiDAR distillation from the frozen teacher (DIR/checkpoints, orbax;
   DIR/metrics.jsonl), resuming from the latest checkpoint;
4. probe: linear probing of the pretrained backbone and of a random-initialised one on the
   embedded validation scenes (DIR/eval.json), both mIoU printed.
Other jobs (config.job): linear_probe, finetune, robustness, panoptic, detection, zeroshot on a pretrained backbone; prepare
alone (`--shard i/n` takes every n-th item, for a job array over a real dataset).
The config is validated before anything runs, and the workdir is locked while the job runs.
This module is the only one that draws: DIR/pictures holds a frame of each source with its
superpixels, its temporal pair, the loss curves, the prediction of each model on a val scan and
(robustness) the corruption panel.
"""
from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

import jax

from .common.errors import ExpectedError
from .common.lock import hold, hold_data
from .sparse import native
from .config_check import check_capacities, validate
from .data.sources import class_info
from .prepared.cache import PreparedSource
from .prepared.prepare import prepare
from .prepared.report import data_report, print_report, write_report
from .train.distributed import maybe_initialize_distributed


def run(config, workdir, shard: tuple[int, int] = (0, 1)) -> dict:
    validate(config)  # before any work: every problem named at once
    dc = config.distributed
    with hold(workdir, f".process{dc.process_id}" if dc.enabled and dc.num_processes > 1 else ""), \
            jax.default_matmul_precision(str(config.model.matmul_precision)), \
            native.configured(str(config.model.sparse_kernel)):  # both read when a step is traced
        return _run(config, Path(workdir), shard)


def _run(config, workdir: Path, shard) -> dict:
    maybe_initialize_distributed(config)  # before any JAX computation
    if config.job == "prepare":
        return {"dataset": str(prepare(config, workdir, shard=shard))}
    if shard != (0, 1):
        raise ValueError("--shard splits the preparation only (config.job=prepare)")
    root = prepare(config, workdir)  # checks the data once; prepares only what is missing
    with hold_data(root):  # read from here on: no other job may re-prepare it meanwhile
        return _after_prepare(config, workdir, root)


def _after_prepare(config, workdir: Path, root: Path) -> dict:
    check_capacities(config, root)  # before pretraining: a later stage that cannot fit fails now
    report = data_report(root, config, teacher_stride=teacher_stride(config))
    write_report(report, workdir / "data_report.json")
    print_report(report)
    data_pictures(config, root, workdir / "pictures")
    print(f"pictures in {workdir / 'pictures'}, report in {workdir / 'data_report.json'}")
    out = {"data": report}
    if config.job == "pretrain":
        state, out["pretrain"] = _pretrain(config, workdir)
        if config.probe.enabled:
            out["eval"] = probe_both(config, root, state, workdir)
        return out
    backbones = downstream_backbones(config, workdir, out)
    if config.job == "robustness":
        from .downstream.robustness import robustness, source_info
        from .downstream.target import probe_classes, probe_source
        from .viz.corruption_panel import corruption_panel
        from .viz.draw import class_palette

        src = PreparedSource(root, "val", probe_source(config).name)
        pic = corruption_panel(src[0], workdir / "pictures" / "corruptions.png", info=source_info(config),
                               palette=class_palette(len(probe_classes(config)[0])))
        print(f"corruption panel: {pic}")
        out["robustness"] = robustness(config, root, backbones, workdir)
    elif config.job == "panoptic":
        from .downstream.panoptic import panoptic

        out["eval"], first_scan = panoptic(config, root, backbones, workdir)
        instance_pictures(config, root, first_scan, workdir / "pictures")
    elif config.job == "zeroshot":
        from .downstream.zeroshot import zeroshot

        out["eval"], first_scan = zeroshot(config, root, backbones, workdir)
        prediction_pictures(config, root, first_scan, workdir / "pictures", prefix="zeroshot")
    elif config.job == "detection":
        from .downstream.detection import detection

        out["eval"], first_scan = detection(config, root, backbones, workdir)
        detection_pictures(config, root, first_scan, workdir / "pictures")
    else:
        from .downstream.probe_and_finetune import downstream

        out["eval"], first_scan = downstream(config, root, backbones, workdir, config.job)
        prediction_pictures(config, root, first_scan, workdir / "pictures")
    return out


def teacher_stride(config) -> int:
    """The frozen teacher's output stride (the data report counts its cells per superpixel)."""
    from .models.teachers import teacher_stride as stride

    return stride(config.teacher.name, config.teacher.endpoint)


def _pretrain(config, workdir):
    from .train.loop import pretrain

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
    import jax

    from .train.checkpoint import load_backbone

    ck = config.downstream.checkpoint
    if ck == "random":
        return {}
    if ck == "":
        state, out["pretrain"] = _pretrain(config, workdir)
        state = jax.device_get(state)
        return {"pretrained": (state["params"]["backbone"], state["batch_stats"]["backbone"])}
    params, stats, meta = load_backbone(ck)
    print(f"backbone from {ck} (step {meta.get('step')})")
    return {"pretrained": (params, stats)}


def probe_both(config, root, state, workdir) -> dict:
    """Linear-probe the pretrained backbone and a random one the same way; write eval.json."""
    import jax

    from .downstream.features import random_backbone, reestimate_batch_stats
    from .downstream.probe import linear_probe
    from .downstream.target import probe_classes

    state = jax.device_get(state)
    CLASS_NAMES = probe_classes(config)[0]
    pre = linear_probe(config, root, state["params"]["backbone"], state["batch_stats"]["backbone"], CLASS_NAMES)
    rp, rs = random_backbone(config, root)
    rnd = linear_probe(config, root, rp, rs, CLASS_NAMES)
    rnd_bn = linear_probe(config, root, *reestimate_batch_stats(config, rp, rs, root), CLASS_NAMES)
    result = {"miou": pre["miou"], "per_class_iou": pre["per_class_iou"], "pretrained": pre, "random_init": rnd,
              "random_init_bn": rnd_bn}
    (Path(workdir) / "eval.json").write_text(json.dumps(result, indent=1))
    print(f"linear probe on {pre['source']} val ({pre['val_points']} points): pretrained mIoU "
          f"{100 * pre['miou']:.2f} | random init {100 * rnd['miou']:.2f} | random init, batch norm re-estimated "
          f"{100 * rnd_bn['miou']:.2f}")
    return result


# ----------------------------------------------------------------------------------- pictures
def data_pictures(config, root, out_dir) -> None:
    """The first train frame of each source with its superpixels and superpoints, and its
    temporal pair in BEV coloured by segment."""
    from .viz.draw import class_palette
    from .viz.frame_pictures import frame_pictures, temporal_pair_picture

    kind = config.data.superpixel_kinds[0]
    for src_cfg in config.data.sources.values():
        src = PreparedSource(root, "train", src_cfg.name)
        maps, classes = src.superpixels(0, kind)
        frame_pictures(src[0], maps, out_dir, classes,
                       palette=class_palette(len(class_info(src_cfg.name, src_cfg.options)[0])))
        temporal_pair_picture(src, 0, out_dir)


def loss_curve_picture(workdir):
    """DIR/pictures/loss_curves.png from DIR/metrics.jsonl (None when nothing was logged)."""
    from .train.metric_log import read_metrics
    from .viz.curves import loss_curves

    records = read_metrics(Path(workdir) / "metrics.jsonl")
    if not records:
        return None
    return loss_curves(records, Path(workdir) / "pictures" / "loss_curves.png", f"pretraining, {Path(workdir).name}")


def prediction_pictures(config, root, first_scan: dict, out_dir, prefix: str = "prediction") -> None:
    """The first val scan in BEV coloured by each model's prediction, errors in red
    (OUT_DIR/<prefix>_<model>.png)."""
    from .downstream.target import probe_classes, probe_source
    from .viz.draw import class_palette
    from .viz.prediction import prediction_bev

    f = PreparedSource(root, "val", probe_source(config).name)[0]
    palette = class_palette(len(probe_classes(config)[0]))
    for name, pred in first_scan.items():
        prediction_bev(f, pred, Path(out_dir) / f"{prefix}_{name}.png", palette)


def instance_pictures(config, root, first_scan: dict, out_dir) -> None:
    """The first val scan in BEV coloured by each model's predicted instance (stuff grey)."""
    from .downstream.target import probe_source
    from .viz.prediction import instance_bev

    f = PreparedSource(root, "val", probe_source(config).name)[0]
    for name, (_, inst) in first_scan.items():
        instance_bev(f, inst, Path(out_dir) / f"panoptic_{name}.png")


PICTURE_SCORE = 0.3  # the detection pictures draw predictions scoring at least this


def detection_pictures(config, root, first_scan: dict, out_dir) -> None:
    """The first val scan in BEV with its ground-truth boxes (blue) and each model's scoring at
    least PICTURE_SCORE (red), as the paper's qualitative figure."""
    from .downstream.target import probe_source
    from .viz.prediction import detection_bev

    f = PreparedSource(root, "val", probe_source(config).name)[0]
    for name, (boxes, scores) in first_scan.items():
        detection_bev(f, boxes, Path(out_dir) / f"detection_{name}.png", scores, PICTURE_SCORE)


def enable_compilation_cache():
    """Re-runs and resumed runs reuse compiled programs (XLA compile is a large share on CPU)."""
    import jax

    path = os.environ.get("LARGEAD_JAX_CACHE", os.path.expanduser("~/.cache/largead_jax/xla"))
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def main():
    from .common.cli import run as cli_run

    enable_compilation_cache()

    def extra(flags):
        flags.DEFINE_string("shard", "0/1", "i/n: with config.job=prepare, prepare every n-th item starting at i")

    def job(config, workdir, flags):
        try:
            i, n = (int(v) for v in flags.shard.split("/"))
        except ValueError:
            raise SystemExit(f"error: --shard {flags.shard!r}: expected i/n") from None
        if not 0 <= i < n:
            raise SystemExit(f"error: --shard {flags.shard!r}: expected i/n with n >= 1 and 0 <= i < n")
        if (i, n) != (0, 1) and config.job != "prepare":
            raise SystemExit(f"error: --shard {flags.shard!r} splits the preparation only (--config.job=prepare), "
                             f"not a {config.job!r} job")
        with reported_errors():
            run(config, workdir, (i, n))

    cli_run(job, extra)


@contextlib.contextmanager
def reported_errors():
    """Expected failures (bad config, bad data, a busy workdir, a full disk) end the job with
    their message and exit status 1, not a traceback of hundreds of lines; LARGEAD_TRACEBACK=1
    shows the traceback too."""
    try:
        yield
    except BaseException as e:
        expected = isinstance(e, ExpectedError) or (isinstance(e, OSError) and e.filename is not None)
        if not expected or os.environ.get("LARGEAD_TRACEBACK") == "1":
            raise
        import sys

        where = f" ({e.filename})" if isinstance(e, OSError) and e.filename and str(e.filename) not in str(e) else ""
        print(f"error: {type(e).__name__}: {e}{where}", file=sys.stderr)
        raise SystemExit(1) from None


if __name__ == "__main__":
    main()
