"""Temporal segments of the prepared frames (Sec. 4.3): for every run of `frames` consecutive
frames of a sequence, RANSAC + HDBSCAN (temporal_segments.py) over the group, written for its
anchor (the first frame) and its partner (the last)."""
from __future__ import annotations

import dataclasses
import time
import zlib
from pathlib import Path

from ..common.progress import progress as progress_bar
from . import cache
from .pool import run_jobs
from .temporal_segments import SegmentParams, temporal_segments


def temporal_params(data_cfg) -> SegmentParams | None:
    """SegmentParams of config.data.temporal, or None when temporal segments are off."""
    tc = data_cfg.temporal
    if not tc.enabled:
        return None
    return SegmentParams.from_config({k: v for k, v in tc.items() if k != "enabled"})


def temporal_groups(items, frames: int):
    """(anchor, group) for every run of `frames` consecutive indices of one sequence among the
    prepared item names `<sequence>_<index:06d>`; the pair is (anchor, group[-1])."""
    seqs: dict = {}
    for it in items:
        seq, idx = it.rsplit("_", 1)
        seqs.setdefault(seq, {})[int(idx)] = it
    out = []
    for seq in sorted(seqs):
        have = seqs[seq]
        for idx in sorted(have):
            group = [have.get(idx + k) for k in range(frames)]
            if all(g is not None for g in group):
                out.append((group[0], group))
    return out


def _frame_shas(out_dir: Path, group) -> dict:
    """The sha256 of each prepared frame of a group (what its segments were computed from)."""
    out = {}
    for it in group:
        rec = cache.load_json(Path(out_dir) / "done" / f"{it}.json", "done record")
        out[it] = rec["sha256"][rec["frame"]]
    return out


def temporal_todo(out_dir: Path, params: SegmentParams, shard=(0, 1)) -> list:
    """The groups of one prepared source folder whose segments are missing, damaged, or were
    made with other parameters or from other frames."""
    items = sorted(p.stem for p in (Path(out_dir) / "done").glob("*.json"))
    want = dataclasses.asdict(params)
    todo = []
    for anchor, group in temporal_groups(items, params.frames)[shard[0]::shard[1]]:
        try:
            rec = cache.read_temporal_record(out_dir, anchor)
        except cache.CacheError:
            rec = None  # a damaged record is redone
        npz, _ = cache.temporal_paths(out_dir, anchor)
        if (rec is None or rec.get("params") != want or rec.get("frames") != _frame_shas(out_dir, group)
                or not cache.file_ok(npz, rec.get("sha256", ""))):
            todo.append(group)
    return todo


def _temporal_job(args):
    out_dir, group, params = args
    frames = [cache.read_frame(out_dir, it) for it in group]
    seed = zlib.crc32(group[0].encode())  # RANSAC draws, deterministic per anchor
    t0 = time.perf_counter()
    ids = temporal_segments(frames, params, seed=seed)
    cache.write_temporal(out_dir, group[0], group[-1], ids[0], ids[-1], dataclasses.asdict(params),
                         _frame_shas(out_dir, group), seconds=time.perf_counter() - t0)
    return int(ids[0].max()) + 1


def prepare_temporal(out_dir: Path, params: SegmentParams, shard=(0, 1), workers: int = 1,
                     progress: bool = True, label: str = "") -> int:
    """Temporal segments for every anchor of one prepared source folder (after its frames);
    returns the number of groups done."""
    jobs = [(out_dir, group, params) for group in temporal_todo(out_dir, params, shard)]
    bar = progress_bar(total=len(jobs), desc=f"temporal segments {label}", unit="pair", enabled=progress and bool(jobs))
    for _ in run_jobs(_temporal_job, jobs, workers):
        bar.update()
    bar.close()
    return len(jobs)
