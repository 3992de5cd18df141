"""Offline preparation: frames and superpixel maps of every configured source, cached on disk.

    python -m largead_jax.data.prepare --config configs/multisource.py --workdir DIR [--shard i/n]

Writes to `config.data.dataset_dir` (default DIR/data). Finished items are skipped, so a killed
run resumes where it stopped; `--shard i/n` takes every n-th item (deterministic), so a job array
can spread a real dataset over machines. The main job calls `prepare()` when its data are missing.
"""
from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import io
import json
import logging
import zlib
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..superpixels.simulated_vfm import simulated_vfm
from ..superpixels.slic import slic_superpixels
from ..superpixels.vfm_files import load_vfm_masks
from . import cache
from .sources import load_source
from .readers.common import ReaderError
from .temporal_segments import SegmentParams, temporal_segments

log = logging.getLogger(__name__)
SUPERPIXEL_KINDS = ("slic", "sam", "seem")


def dataset_dir(config, workdir) -> Path:
    d = config.data.get("dataset_dir", "")
    return Path(d) if d else Path(workdir) / "data"


def open_source(src_cfg, split: str):
    """The raw source named by one entry of config.data.sources."""
    name = src_cfg.name
    if name.startswith("synthetic:"):
        scenes = src_cfg.train_scenes if split == "train" else src_cfg.val_scenes
        return load_source(name, split=split, num_scenes=scenes, frames_per_scene=src_cfg.frames_per_scene,
                           seed=src_cfg.get("seed", 0))
    return load_source(name, root=src_cfg.root or None, split=split, **dict(src_cfg.get("options", {})))


def superpixel_maps(frame, kind: str, slic_cfg=None, vfm_dir=None):
    """(id maps per camera, classes per camera or None) for one frame. VFM kinds come from the
    renderer's buffers (the embedded scenes) or from masks imported into `vfm_dir`
    (superpixels/vfm_files.py) for real datasets."""
    if kind == "slic":
        kw = dict(slic_cfg or {})
        return [slic_superpixels(c.image, **kw) for c in frame.cameras], None
    if kind in ("sam", "seem"):
        if all(c.semantic is not None for c in frame.cameras):
            out = [simulated_vfm(c, kind) for c in frame.cameras]
        elif vfm_dir:
            item = cache.item_name(frame)
            out = [load_vfm_masks(vfm_dir, kind, item, c.name, c.hw) for c in frame.cameras]
        else:
            raise ValueError(f"source {frame.source}: '{kind}' superpixels need VFM masks computed offline; set the "
                             f"source's vfm_dir (see largead_jax/superpixels/vfm_files.py)")
        maps = [m for m, _ in out]
        return maps, (None if kind == "sam" else [c for _, c in out])
    raise ValueError(f"unknown superpixel kind {kind!r}; choose from {SUPERPIXEL_KINDS}")


def prepare_item(out_dir: Path, frame, kinds, slic_cfg=None, vfm_dir=None) -> dict:
    """Write one frame and its superpixels; the done record goes last."""
    item = cache.item_name(frame)
    shas, rec = {}, {"frame": f"frames/{item}.npz", "superpixels": {}}
    shas[rec["frame"]] = cache.atomic_write_bytes(out_dir / rec["frame"], cache.frame_to_bytes(frame))
    for kind in kinds:
        maps, classes = superpixel_maps(frame, kind, slic_cfg, vfm_dir)
        entry = {"maps": [], "counts": [int(m.max()) + 1 if (m >= 0).any() else 0 for m in maps]}
        for cam, m in zip(frame.cameras, maps):
            rel = f"superpixels/{kind}/{item}_{cam.name}.png"
            shas[rel] = cache.atomic_write_bytes(out_dir / rel, cache.ids_to_png(m))
            entry["maps"].append(rel)
        if classes is not None:
            rel = f"superpixels/{kind}/{item}.classes.npy"
            buf = io.BytesIO()
            np.save(buf, np.concatenate([np.asarray(c, np.int32) for c in classes]))
            shas[rel] = cache.atomic_write_bytes(out_dir / rel, buf.getvalue())
            entry["classes"] = rel
        rec["superpixels"][kind] = entry
    f = frame.features.astype(np.float64)
    rec["feature_sums"] = {"count": int(f.shape[0]), "sum": f.sum(0).tolist(), "sumsq": (f * f).sum(0).tolist(),
                           "names": list(frame.feature_names)}
    rec["sha256"] = shas
    cache.atomic_write_bytes(out_dir / "done" / f"{item}.json", json.dumps(rec).encode())
    return rec


_OPEN: dict = {}


def _work(args):
    src_cfg, split, i, out_dir, kinds, slic_cfg = args
    key = (src_cfg.to_json(), split)
    if key not in _OPEN:  # one open source per worker process, not one per item
        _OPEN[key] = open_source(src_cfg, split)
    try:
        frame = _OPEN[key][i]
    except ReaderError as e:
        if src_cfg.get("on_error", "raise") != "skip":
            raise
        return {"skipped": i, "error": str(e)}
    return prepare_item(out_dir, frame, kinds, slic_cfg, src_cfg.get("vfm_dir") or None)


def _record_skips(out_dir: Path, skips: list, label: str) -> None:
    """Bad frames skipped on request (on_error="skip"): counted, logged, listed in skipped.json."""
    path = Path(out_dir) / "skipped.json"
    old = json.loads(path.read_text()) if path.exists() else []
    merged = {r["skipped"]: r for r in old + skips}
    if merged:
        cache.atomic_write_bytes(path, json.dumps(sorted(merged.values(), key=lambda r: r["skipped"]), indent=1).encode())
    for r in skips:
        log.warning("%s: skipped item %d: %s", label, r["skipped"], r["error"])
    if skips:
        log.warning("%s: %d bad frames skipped (listed in %s)", label, len(skips), path)


def temporal_params(config) -> SegmentParams | None:
    """SegmentParams of config.data.temporal, or None when temporal segments are off."""
    tc = config.data.get("temporal")
    if tc is None or not tc.get("enabled", False):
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


def _temporal_work(args):
    out_dir, group, params = args
    frames = [cache.read_frame(out_dir, it) for it in group]
    seed = zlib.crc32(group[0].encode())  # RANSAC draws, deterministic per anchor
    ids = temporal_segments(frames, params, seed=seed)
    cache.write_temporal(out_dir, group[0], group[-1], ids[0], ids[-1], dataclasses.asdict(params))
    return int(ids[0].max()) + 1


def prepare_temporal(out_dir: Path, params: SegmentParams, shard=(0, 1), workers: int = 1,
                     progress: bool = True, label: str = "") -> int:
    """Temporal segments for every anchor of one prepared source folder (after its frames).
    Anchors whose record exists with the same parameters are skipped; returns the number done."""
    items = sorted(p.stem for p in (Path(out_dir) / "done").glob("*.json"))
    want = dataclasses.asdict(params)
    groups = temporal_groups(items, params.frames)[shard[0]::shard[1]]
    todo = []
    for anchor, group in groups:
        rec = cache.read_temporal_record(out_dir, anchor)
        if rec is None or rec["params"] != want:
            todo.append((out_dir, group, params))
    bar = tqdm(total=len(todo), desc=f"temporal segments {label}", disable=not progress or not todo, unit="pair")
    if workers > 1 and len(todo) > 1:
        with cf.ProcessPoolExecutor(workers) as ex:
            for _ in ex.map(_temporal_work, todo):
                bar.update()
    else:
        for j in todo:
            _temporal_work(j)
            bar.update()
    bar.close()
    return len(todo)


def _feature_stats(out_dir: Path) -> dict:
    count, s, ss, names = 0, None, None, None
    for p in sorted((out_dir / "done").glob("*.json")):
        fs = json.loads(p.read_text())["feature_sums"]
        count += fs["count"]
        s = np.asarray(fs["sum"]) if s is None else s + fs["sum"]
        ss = np.asarray(fs["sumsq"]) if ss is None else ss + fs["sumsq"]
        names = fs["names"]
    mean = s / max(count, 1)
    std = np.sqrt(np.maximum(ss / max(count, 1) - mean ** 2, 0.0))
    return {"names": names, "mean": mean.tolist(), "std": np.maximum(std, 1e-6).tolist(), "points": count}


def prepare(config, workdir, shard: tuple[int, int] = (0, 1), workers: int | None = None,
            splits=("train", "val"), progress: bool = True) -> Path:
    """Prepare every source of config.data.sources; returns the dataset folder."""
    root = dataset_dir(config, workdir)
    kinds = tuple(config.data.superpixels)
    for k in kinds:
        if k not in SUPERPIXEL_KINDS:
            raise ValueError(f"config.data.superpixels: unknown kind {k!r}; choose from {SUPERPIXEL_KINDS}")
    slic_cfg = dict(config.data.get("slic", {}))
    si, sn = shard
    if not 0 <= si < sn:
        raise ValueError(f"shard {si}/{sn}: need 0 <= i < n")
    workers = workers or int(config.data.get("prepare_workers", 1))
    manifest = {"version": cache.FORMAT_VERSION, "sources": {}, "superpixels": list(kinds)}
    for key, src_cfg in sorted(config.data.sources.items()):
        for split in splits:
            out_dir = cache.source_dir(root, src_cfg.name, split)
            src = open_source(src_cfg, split)
            todo = []
            for i in range(si, len(src), sn):
                # the done record names the item; synthetic items are named before generating
                name = _item_name_of(src, i)
                if name is None or not (out_dir / "done" / f"{name}.json").exists():
                    todo.append(i)
            skipped = len(range(si, len(src), sn)) - len(todo)
            if skipped:
                log.info("%s/%s: %d items already prepared, skipped", src_cfg.name, split, skipped)
            jobs = [(src_cfg, split, i, out_dir, kinds, slic_cfg) for i in todo]
            bar = tqdm(total=len(jobs), desc=f"prepare {src_cfg.name} {split}", disable=not progress or not jobs,
                       unit="frame")
            skips = []
            if workers > 1 and len(jobs) > 1:
                with cf.ProcessPoolExecutor(workers) as ex:
                    for r in ex.map(_work, jobs):
                        if "skipped" in r:
                            skips.append(r)
                        bar.update()
            else:
                for j in jobs:
                    r = _work(j)
                    if "skipped" in r:
                        skips.append(r)
                    bar.update()
            bar.close()
            _record_skips(out_dir, skips, f"{src_cfg.name}/{split}")
            tparams = temporal_params(config)
            if tparams is not None and split == "train":  # temporal pairs serve pretraining only
                prepare_temporal(out_dir, tparams, shard, workers, progress, f"{src_cfg.name} {split}")
            if sn == 1:
                stats = _feature_stats(out_dir)
                cache.atomic_write_bytes(out_dir / "stats.json", json.dumps(stats, indent=1).encode())
            manifest["sources"][src_cfg.name] = {"key": key, "splits": sorted(
                set(manifest["sources"].get(src_cfg.name, {}).get("splits", [])) | {split})}
    if sn == 1:
        cache.atomic_write_bytes(root / "manifest.json", json.dumps(manifest, indent=1).encode())
    return root


def _item_name_of(src, i: int):
    if hasattr(src, "item_name"):  # real readers name items without reading them
        return src.item_name(i)
    if hasattr(src, "frames_per_scene"):
        s, k = divmod(i, src.frames_per_scene)
        return f"{src.sequence_name(s)}_{k:06d}"
    return None


def is_prepared(config, workdir, splits=("train", "val")) -> bool:
    root = dataset_dir(config, workdir)
    if not (root / "manifest.json").exists():
        return False
    for src_cfg in config.data.sources.values():
        for split in splits:
            src = open_source(src_cfg, split)
            d = cache.source_dir(root, src_cfg.name, split)
            skipped = len(json.loads((d / "skipped.json").read_text())) if (d / "skipped.json").exists() else 0
            if not (d / "stats.json").exists() or len(list((d / "done").glob("*.json"))) + skipped < len(src):
                return False
            tparams = temporal_params(config)
            if tparams is not None and split == "train":
                want = dataclasses.asdict(tparams)
                items = sorted(p.stem for p in (d / "done").glob("*.json"))
                for anchor, _ in temporal_groups(items, tparams.frames):
                    rec = cache.read_temporal_record(d, anchor)
                    if rec is None or rec["params"] != want:
                        return False
    return True


def _cli(config, workdir, FLAGS):
    si, sn = (int(v) for v in FLAGS.shard.split("/"))
    root = prepare(config, workdir, shard=(si, sn), workers=FLAGS.workers)
    print(f"prepared dataset at {root}")


def main():
    from ..cli import run

    def extra(flags):
        flags.DEFINE_string("shard", "0/1", "i/n: prepare every n-th item starting at i")
        flags.DEFINE_integer("workers", None, "worker processes (default config.data.prepare_workers)")

    run(_cli, extra)


if __name__ == "__main__":
    main()
