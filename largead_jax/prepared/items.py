"""One prepared item: a frame and its superpixel maps of every kind, then its done record."""
from __future__ import annotations

import dataclasses
import io
import json
import os
import time
from pathlib import Path

import cv2
import numpy as np

from ..common.fingerprint import fingerprint, flatten
from ..data.projection import scaled_intrinsics
from ..data.readers.common import ReaderError
from ..data.sources import is_synthetic, load_source
from ..superpixels.kinds import resize_ids, superpixel_maps, working_hw
from ..superpixels.simulated_vfm import RULES_VERSION
from ..superpixels.vfm_files import vfm_paths
from . import cache
from .feature_stats import feature_sums


def open_source(src_cfg, split: str):
    """The raw source named by one entry of config.data.sources."""
    name, options = src_cfg.name, dict(src_cfg.options)
    if is_synthetic(name):
        return load_source(name, split=split, num_scenes=options[f"{split}_scenes"],
                           frames_per_scene=options["frames_per_scene"], seed=options["seed"],
                           sweeps=int(options.get("sweeps", 1)))
    return load_source(name, root=src_cfg.root or None, split=split, **options)


def superpixel_settings(data_cfg) -> dict:
    """What the superpixel maps depend on besides the image: SLIC's parameters and the working
    resolution (config.data's slic and image_max_pixels; superpixels/kinds.working_hw)."""
    return {**dict(data_cfg.slic), "max_pixels": int(data_cfg.image_max_pixels)}


def stored_frame(frame, max_pixels: int):
    """The frame as prepare stores it: each camera image larger than max_pixels shrunk to the
    working size (superpixels/kinds.working_hw; INTER_AREA, intrinsics rescaled, renderer
    buffers by nearest neighbour). A 1600 x 900 image is 4.3 MB raw; its 322 x 572 copy keeps
    what training (at pretrain.image_hw) reads, in a ninth of the time and the disk."""
    cams = []
    for c in frame.cameras:
        hw = working_hw(c.hw, max_pixels)
        if hw == tuple(c.hw):
            cams.append(c)
            continue
        buf = {f: None if getattr(c, f) is None else resize_ids(getattr(c, f), hw) for f in ("semantic", "instance",
                                                                                             "part")}
        img = cv2.resize(c.image, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)
        cams.append(dataclasses.replace(c, image=img, K=scaled_intrinsics(c.K, c.hw, hw), **buf))
    return dataclasses.replace(frame, cameras=cams)


def item_fingerprint(src_cfg, kinds, slic_cfg) -> str:
    """What an item's files depend on: the source entry (not its share or on_error), the
    superpixel kinds and SLIC's parameters, the cache format, the simulated VFM's rules."""
    return fingerprint(flatten({"source": {k: src_cfg[k] for k in ("name", "root", "vfm_dir", "options")},
                                "kinds": {"kinds": list(kinds)}, "slic": dict(slic_cfg or {}),
                                "versions": {"cache": cache.FORMAT_VERSION, "simulated_vfm": RULES_VERSION}}))


def file_stamps(paths) -> dict:
    """{path: [size, mtime in ns], or None when absent} of an item's input files: cheap to
    compare at every prepare (hashing a dataset would read it all again)."""
    out = {}
    for p in paths:
        try:
            st = os.stat(p)
            out[str(p)] = [st.st_size, st.st_mtime_ns]
        except OSError:
            out[str(p)] = None
    return out


def item_inputs(src, i: int, frame, kinds, vfm_dir) -> list:
    """The dataset files item i was made from: the reader's, and the imported VFM masks."""
    paths = list(src.inputs(i))
    if vfm_dir:
        for kind in (k for k in kinds if k in ("sam", "seem")):
            for cam in frame.cameras:
                if cam.semantic is None:  # imported, not simulated
                    paths += vfm_paths(vfm_dir, kind, frame.item, cam.name)
    return paths


def record_ok(out_dir: Path, item: str, fp: str) -> bool:
    """Whether item's done record exists, parses, was made with fingerprint `fp` from input files
    that have not changed since (size, mtime, presence), and every file it lists is there with
    its sha256 (a damaged or deleted file, a rewritten label file or re-run masks: redone)."""
    path = Path(out_dir) / "done" / f"{item}.json"
    if not path.exists():
        return False
    try:
        rec = cache.load_json(path, "done record")
        if rec.get("fingerprint") != fp or file_stamps(rec["inputs"]) != rec["inputs"]:
            return False
        return all(cache.file_ok(Path(out_dir) / f, sha) for f, sha in rec["sha256"].items())
    except (cache.CacheError, KeyError, TypeError, AttributeError):
        return False


def item_superpixels(frame, kinds, slic_cfg=None, vfm_dir=None, num_classes: int | None = None,
                     seconds: dict | None = None) -> dict:
    """kind -> (id maps, classes) of one frame; VFM classes are checked against `num_classes`
    (the L_cdp class count) here, at preparation time, not minutes into training. seconds:
    filled with each kind's time ("superpixels.<kind>")."""
    out = {}
    for kind in kinds:
        t0 = time.perf_counter()
        maps, classes = superpixel_maps(frame, kind, slic_cfg, vfm_dir)
        if seconds is not None:
            seconds[f"superpixels.{kind}"] = time.perf_counter() - t0
        for cam, cl in zip(frame.cameras, classes or []):
            cl = np.asarray(cl)
            if num_classes is not None and len(cl) and (cl.min() < 0 or cl.max() >= num_classes):
                raise ReaderError(f"{kind} masks of {frame.item} / {cam.name}: class {int(cl.max())} outside "
                                  f"0..{num_classes - 1} (loss.cdp.num_classes; remap the VFM's category ids or "
                                  "raise it)")
        out[kind] = (maps, classes)
    return out


def prepare_item(out_dir: Path, frame, superpixels: dict, fp: str = "", inputs: dict | None = None,
                 seconds: dict | None = None) -> dict:
    """Write one frame and its superpixels (kind -> (maps, classes)); the done record goes last.
    inputs: file_stamps of the dataset files the item was made from; seconds: the time of each
    stage so far (read, superpixels), kept in the record with statistics and write added."""
    t0 = time.perf_counter()
    item = frame.item
    shas, rec = {}, {"frame": f"frames/{item}.npz", "superpixels": {}, "fingerprint": fp, "inputs": inputs or {}}
    shas[rec["frame"]] = cache.atomic_write_bytes(out_dir / rec["frame"], cache.frame_to_bytes(frame))
    for kind, (maps, classes) in superpixels.items():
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
    t1 = time.perf_counter()
    rec["feature_sums"] = feature_sums(frame)
    t2 = time.perf_counter()
    rec["sha256"] = shas
    rec["seconds"] = {**(seconds or {}), "statistics": t2 - t1, "write": t1 - t0}
    cache.atomic_write_bytes(out_dir / "done" / f"{item}.json", json.dumps(rec).encode())
    return rec


_OPEN: dict = {}


def item_job(args):
    """Worker body: prepare item i of a source (opened once per worker process). Any failure of
    the frame itself (reading it, its checks, its superpixels) is a ReaderError naming the file
    or record, or, when the source says on_error="skip", a reported skip; writing is not skipped
    (a full disk is not a bad frame)."""
    src_cfg, split, i, out_dir, kinds, slic_cfg, fp, num_classes = args
    key = (src_cfg.to_json(), split)
    if key not in _OPEN:  # one open source per worker process, not one per item
        _OPEN[key] = open_source(src_cfg, split)
    src = _OPEN[key]
    try:
        t0 = time.perf_counter()
        frame = src[i]
        seconds = {"read": time.perf_counter() - t0}
        sp = item_superpixels(frame, kinds, slic_cfg, src_cfg.vfm_dir or None, num_classes, seconds)
        # stamped after the read: a file rewritten meanwhile makes the next prepare redo the item
        inputs = file_stamps(item_inputs(src, i, frame, kinds, src_cfg.vfm_dir or None))
        t0 = time.perf_counter()
        frame = stored_frame(frame, int(slic_cfg.get("max_pixels", 0)))   # superpixels were cut at this size
        seconds["resize"] = time.perf_counter() - t0
    except Exception as e:  # noqa: BLE001 - every failure of one frame, whatever raised it
        err = e if isinstance(e, ReaderError) else ReaderError(f"{src.describe(i)}: {type(e).__name__}: {e}")
        if src_cfg.on_error != "skip":
            raise err from (None if err is e else e)
        return {"skipped": i, "item": src.item_name(i), "error": str(err)}
    return prepare_item(out_dir, frame, sp, fp, inputs, seconds)

