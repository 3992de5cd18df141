"""The main job.

    python -m largead_jax.main --config configs/multisource.py --workdir DIR [--config.a.b=v]

Stages, each skipped when its output is already there (so a re-run resumes):
1. prepare: frames, superpixels and temporal segments of every configured source under DIR/data (embedded
   procedural scenes by default; nothing needs downloading);
2. report: superpixel / superpoint statistics per source and kind (DIR/data_report.json) and
   pictures of the first frame of each source and of its temporal pair (DIR/pictures);
3. pretrain: image-to-LiDAR distillation from the frozen teacher (DIR/checkpoints, orbax;
   DIR/metrics.jsonl), resuming from the latest checkpoint;
4. probe: linear probing of the pretrained backbone and of a random-initialised one on the
   embedded validation scenes (DIR/eval.json), both mIoU printed.
"""
from __future__ import annotations

import logging
from pathlib import Path

from .data.cache import PreparedSource
from .data.prepare import is_prepared, prepare
from .data.report import data_report, print_report, write_report
from .train.pretrain import maybe_initialize_distributed, pretrain
from .data.sources import class_info
from .viz.draw import class_palette
from .viz.frame_pictures import frame_pictures, temporal_pair_picture

log = logging.getLogger(__name__)


def run(config, workdir) -> dict:
    if config.get("job", "pretrain") not in JOBS:  # refused before any data is prepared
        raise ValueError(f"config.job {config.get('job')!r}: choose from {JOBS}")
    maybe_initialize_distributed(config)  # before any JAX computation
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    if not is_prepared(config, workdir):
        log.info("preparing data under %s", workdir / "data")
    root = prepare(config, workdir)  # skips every finished item
    report = data_report(root, config)
    write_report(report, workdir / "data_report.json")
    print_report(report)
    kind = config.data.superpixels[0]
    for src_cfg in config.data.sources.values():
        src = PreparedSource(root, "train", src_cfg.name)
        maps, classes = src.superpixels(0, kind)
        frame_pictures(src[0], maps, workdir / "pictures", classes,
                       palette=class_palette(len(class_info(src_cfg.name, src_cfg.get("options"))[0])))
        temporal_pair_picture(src, 0, workdir / "pictures")
    print(f"pictures in {workdir / 'pictures'}, report in {workdir / 'data_report.json'}")
    job = config.get("job", "pretrain")
    out = {"data": report}
    if job == "pretrain":
        state, out["pretrain"] = _pretrain(config, workdir)
        if config.probe.enabled:
            out["eval"] = probe_both(config, root, state, workdir)
        return out
    backbones = downstream_backbones(config, workdir, out)
    if job == "robustness":
        from .eval.linear_probe import probe_classes, probe_source
        from .eval.robustness import robustness, source_info
        from .viz.corruption_panel import corruption_panel

        src = PreparedSource(root, "val", probe_source(config).name)

        pic = corruption_panel(src[0], workdir / "pictures" / "corruptions.png", info=source_info(config),
                               palette=class_palette(len(probe_classes(config)[0])))
        print(f"corruption panel: {pic}")
        out["robustness"] = robustness(config, root, backbones, workdir)
    else:
        from .eval.downstream import downstream

        out["eval"] = downstream(config, root, backbones, workdir, job)
    return out


JOBS = ("pretrain", "linear_probe", "finetune", "robustness")


def _pretrain(config, workdir):
    state, last = pretrain(config, workdir)
    print(f"pretrained {last.get('step')} steps: loss {last.get('loss', float('nan')):.4f}; "
          f"checkpoints in {workdir / 'checkpoints'}, metrics in {workdir / 'metrics.jsonl'}")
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
    import json

    import jax

    from .eval.linear_probe import linear_probe, probe_classes, random_backbone

    state = jax.device_get(state)
    CLASS_NAMES = probe_classes(config)[0]
    pre = linear_probe(config, root, state["params"]["backbone"], state["batch_stats"]["backbone"], CLASS_NAMES)
    rp, rs = random_backbone(config, root)
    rnd = linear_probe(config, root, rp, rs, CLASS_NAMES)
    result = {"miou": pre["miou"], "per_class_iou": pre["per_class_iou"], "pretrained": pre, "random_init": rnd}
    (Path(workdir) / "eval.json").write_text(json.dumps(result, indent=1))
    print(f"linear probe on {pre['source']} val ({pre['val_points']} points): "
          f"pretrained mIoU {100 * pre['miou']:.2f} | random init {100 * rnd['miou']:.2f}")
    return result


def enable_compilation_cache():
    """Re-runs and resumed runs reuse compiled programs (XLA compile is a large share on CPU)."""
    import os

    import jax

    path = os.environ.get("LARGEAD_JAX_CACHE", os.path.expanduser("~/.cache/largead_jax/xla"))
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def main():
    from .cli import run as cli_run

    enable_compilation_cache()
    cli_run(lambda config, workdir, flags: run(config, workdir))


if __name__ == "__main__":
    main()
