"""The main job.

    python -m largead_jax.main --config configs/multisource.py --workdir DIR [--config.a.b=v]

Stages, each skipped when its output is already there (so a re-run resumes):
1. prepare: frames and superpixels of every configured source under DIR/data (embedded
   procedural scenes by default; nothing needs downloading);
2. report: superpixel / superpoint statistics per source and kind (DIR/data_report.json) and
   pictures of the first frame of each source (DIR/pictures);
3. pretrain: image-to-LiDAR distillation from the frozen teacher (DIR/checkpoints, orbax;
   DIR/metrics.jsonl), resuming from the latest checkpoint.
Linear probing and the robustness benchmark attach here as they land (see the issues).
"""
from __future__ import annotations

import logging
from pathlib import Path

from .data.cache import PreparedSource
from .data.prepare import is_prepared, prepare
from .data.report import data_report, print_report, write_report
from .train.pretrain import maybe_initialize_distributed, pretrain
from .viz.frame_pictures import frame_pictures

log = logging.getLogger(__name__)


def run(config, workdir) -> dict:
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
        frame_pictures(src[0], maps, workdir / "pictures", classes)
    print(f"pictures in {workdir / 'pictures'}, report in {workdir / 'data_report.json'}")
    _, last = pretrain(config, workdir)
    print(f"pretrained {last.get('step')} steps: loss {last.get('loss', float('nan')):.4f}; "
          f"checkpoints in {workdir / 'checkpoints'}, metrics in {workdir / 'metrics.jsonl'}")
    return {"data": report, "pretrain": last}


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
