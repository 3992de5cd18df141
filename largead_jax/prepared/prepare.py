"""Offline preparation: frames and superpixel maps of every configured source, cached on disk.

    python -m largead_jax.main --config configs/multisource.py --workdir DIR --config.job=prepare [--shard i/n]

Writes to `config.data.dataset_dir` (default DIR/data). Finished items are skipped, so a killed
run resumes where it stopped; `--shard i/n` takes every n-th item (deterministic), so a job array
can spread a real dataset over machines (a last `--shard 0/1` run completes the pairs across
shards and writes the statistics). The main job calls `prepare()` when its data are missing.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

from ..common.lock import hold_data
from ..common.progress import progress as progress_bar
from ..data.readers.common import ReaderError
from ..superpixels.kinds import SUPERPIXEL_KINDS
from . import cache
from .feature_stats import combine
from .items import item_fingerprint, item_job, open_source, record_ok, superpixel_settings
from .pool import run_jobs, usable_cores
from .skips import record_skips, skipped_count
from .source_check import check_sources
from .temporal import prepare_temporal, temporal_params, temporal_todo

log = logging.getLogger(__name__)


def dataset_dir(data_cfg, workdir) -> Path:
    """config.data.dataset_dir, or WORKDIR/data when it is unset."""
    d = data_cfg.dataset_dir
    return Path(d) if d else Path(workdir) / "data"


def _items_todo(src, out_dir: Path, shard, fp: str) -> tuple[list, int]:
    """(indices of the shard's items to (re)do, number already done): an item is done when its
    done record was made with fingerprint `fp` and every file it lists is intact."""
    mine = range(shard[0], len(src), shard[1])
    todo = [i for i in mine if not record_ok(out_dir, src.item_name(i), fp)]
    return todo, len(mine) - len(todo)


def _write_stats(out_dir: Path) -> None:
    sums = [cache.load_json(p, "done record")["feature_sums"] for p in sorted((out_dir / "done").glob("*.json"))]
    cache.atomic_write_bytes(out_dir / "stats.json", json.dumps(combine(sums), indent=1).encode())


def prepare(config, workdir, shard: tuple[int, int] = (0, 1), workers: int | None = None,
            splits=("train", "val"), progress: bool = True) -> Path:
    """Prepare every source of config.data.sources; returns the dataset folder. The folder is
    locked while it is written: alone by a full prepare, with its kin by one shard of a sharded
    prepare or one process of a multi-process job (common/lock.py)."""
    root = dataset_dir(config.data, workdir)
    dc = config.distributed
    if shard[1] > 1:
        tag = f".shard{shard[0]}of{shard[1]}"
    else:
        tag = f".process{dc.process_id}" if dc.enabled and dc.num_processes > 1 else ""
    if shard == (0, 1):  # nothing to write: a reader's shared lock suffices (jobs on shared data run side by side)
        with hold_data(root, tag=tag):
            if is_prepared(config, workdir, splits, skipped_done=False):
                return root
    check_sources(config.data, splits)   # seconds: a bad root, an empty split named before any work
    log.info("preparing data under %s", root)
    with hold_data(root, writing=not tag, tag=tag):
        return _prepare(config, root, shard, workers, splits, progress)


def _prepare(config, root: Path, shard, workers, splits, progress) -> Path:
    kinds = tuple(config.data.superpixel_kinds)
    for k in kinds:
        if k not in SUPERPIXEL_KINDS:
            raise ValueError(f"config.data.superpixel_kinds: unknown kind {k!r}; choose from {SUPERPIXEL_KINDS}")
    slic_cfg = superpixel_settings(config.data)
    si, sn = shard
    if not 0 <= si < sn:
        raise ValueError(f"shard {si}/{sn}: need 0 <= i < n")
    workers = workers or int(config.data.prepare_workers) or usable_cores()
    tparams = temporal_params(config.data)
    manifest = {"version": cache.FORMAT_VERSION, "sources": {}, "superpixel_kinds": list(kinds)}
    for key, src_cfg in sorted(config.data.sources.items()):
        fp = item_fingerprint(src_cfg, kinds, slic_cfg)
        for split in splits:
            out_dir = cache.source_dir(root, src_cfg.name, split)
            src = open_source(src_cfg, split)
            todo, done = _items_todo(src, out_dir, shard, fp)
            if done:
                log.info("%s/%s: %d items already prepared, skipped", src_cfg.name, split, done)
            names = {src.item_name(i) for i in range(len(src))}
            extra = sorted(p for p in (out_dir / "done").glob("*.json") if p.stem not in names)
            if extra:  # items of another config (more scenes, other sequences) must not be read as ours
                log.warning("%s/%s: %d prepared items are not in this source: dropped", src_cfg.name, split, len(extra))
                for p in extra:
                    p.unlink()
            stale = [i for i in todo if (out_dir / "done" / f"{src.item_name(i)}.json").exists()]
            if stale:
                log.warning("%s/%s: %d prepared items are damaged or were made by another config: redoing them",
                            src_cfg.name, split, len(stale))
                for i in stale:  # the record goes first: a killed redo leaves the item undone, not stale
                    (out_dir / "done" / f"{src.item_name(i)}.json").unlink()
            classes = int(config.loss.cdp.num_classes) if config.loss.cdp.enabled else None
            jobs = [(src_cfg, split, i, out_dir, kinds, slic_cfg, fp, classes) for i in todo]
            bar = progress_bar(total=len(jobs), desc=f"prepare {src_cfg.name} {split}", unit="frame",
                               enabled=progress and bool(jobs))
            skips = []
            for r in run_jobs(item_job, jobs, workers):
                if "skipped" in r:
                    skips.append(r)
                bar.update()
            bar.close()
            record_skips(out_dir, skips, todo, f"{src_cfg.name}/{split}")
            if skips and not any((out_dir / "done").glob("*.json")):
                raise ReaderError(f"{src_cfg.name}/{split}: every frame was skipped ({len(skips)}; the first: "
                                  f"{skips[0]['error']}); see {out_dir / 'skipped.json'}")
            if tparams is not None and split == "train":  # temporal pairs serve pretraining only
                prepare_temporal(out_dir, tparams, shard, workers, progress, f"{src_cfg.name} {split}")
            if sn == 1:
                _write_stats(out_dir)
            manifest["sources"].setdefault(src_cfg.name, {"key": key, "splits": []})["splits"].append(split)
    if sn == 1:
        cache.atomic_write_bytes(root / "manifest.json", json.dumps(manifest, indent=1).encode())
    return root


def is_prepared(config, workdir, splits=("train", "val"), skipped_done: bool = True) -> bool:
    """Whether prepare() would find nothing to do (skipped_done: frames skipped as bad count as
    done; prepare itself tries them again, so a fixed frame is taken)."""
    root = dataset_dir(config.data, workdir)
    if not (root / "manifest.json").exists():
        return False
    tparams = temporal_params(config.data)
    for src_cfg in config.data.sources.values():
        fp = item_fingerprint(src_cfg, tuple(config.data.superpixel_kinds), superpixel_settings(config.data))
        for split in splits:
            d = cache.source_dir(root, src_cfg.name, split)
            src = open_source(src_cfg, split)
            todo, _ = _items_todo(src, d, (0, 1), fp)
            if not (d / "stats.json").exists() or len(todo) > (skipped_count(d) if skipped_done else 0):
                return False
            names = {src.item_name(i) for i in range(len(src))}
            if any(p.stem not in names for p in (d / "done").glob("*.json")):  # items of another config
                return False
            if tparams is not None and split == "train" and temporal_todo(d, tparams):
                return False
    return True
