"""The prepared-dataset cache: frames and superpixel maps on disk, written atomically.

Layout under a dataset folder:
    <source>/<split>/frames/<sequence>_<index:06d>.npz      one Frame (numpy archive)
    <source>/<split>/superpixels/<kind>/<item>_<camera>.png  uint16 PNG, value = id + 1 (0 = none)
    <source>/<split>/superpixels/<kind>/<item>.classes.npy   class per id, when the kind has one
    <source>/<split>/done/<item>.json                        sha256 of each file of the item
    <source>/<split>/stats.json                              per-source feature statistics
    <source>/<split>/temporal/<item>.npz, .json              temporal segments of a pair (temporal.py)
`<source>` is the source name as a folder name (data.sources.source_dirname). An item is
finished when its `done` record exists: it is written last, after every file it lists was
renamed into place, so a killed run leaves at most orphan temporaries that nothing reads.
Readers check the sha256s, so a truncated or corrupted file fails with an error that names it.
"""
from __future__ import annotations

import hashlib
import io
import json
import zipfile
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ..common.errors import ExpectedError
from ..common.files import atomic_write_bytes, load_json as _load_json
from ..data.frame import Boxes, Camera, Frame
from ..data.sources import source_dirname

FORMAT_VERSION = 3  # 2: frames may hold boxes; 3: boxes hold their nuScenes attributes, images the working size
BOX_FIELDS = ("center", "size", "yaw", "velocity", "cls", "instance", "attribute")

__all__ = ["CacheError", "PreparedSource", "atomic_write_bytes", "source_dir", "read_frame"]


class CacheError(ExpectedError, RuntimeError):
    """A cache file is missing, truncated or corrupted."""


def source_dir(root, source: str, split: str) -> Path:
    return Path(root) / source_dirname(source) / split


def file_ok(path: Path, sha: str) -> bool:
    """Whether `path` exists with content of sha256 `sha`."""
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest() == sha
    except OSError:
        return False


def _read_verified(path: Path, sha: str | None) -> bytes:
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise CacheError(f"{path}: missing cache file") from None
    if sha is not None and hashlib.sha256(data).hexdigest() != sha:
        raise CacheError(f"{path}: checksum mismatch (truncated or corrupted cache file; re-run prepare to rebuild it)")
    return data


# ----------------------------------------------------------------------------------- frames
def frame_to_bytes(frame: Frame) -> bytes:
    arrays = dict(points=frame.points, features=frame.features, pose=frame.pose,
                  timestamp=np.float64(frame.timestamp), source=np.str_(frame.source),
                  sequence=np.str_(frame.sequence), index=np.int64(frame.index),
                  feature_names=np.array(frame.feature_names, dtype=np.str_),
                  camera_names=np.array([c.name for c in frame.cameras], dtype=np.str_),
                  version=np.int64(FORMAT_VERSION))
    for field in ("labels", "instances"):
        if getattr(frame, field) is not None:
            arrays[field] = getattr(frame, field)
    if frame.boxes is not None:
        for field in BOX_FIELDS:
            arrays[f"box_{field}"] = getattr(frame.boxes, field)
    for k, cam in enumerate(frame.cameras):
        arrays[f"cam{k}_image"] = cam.image
        arrays[f"cam{k}_K"] = cam.K
        arrays[f"cam{k}_T"] = cam.T_cam_lidar
        for field in ("semantic", "instance", "part"):
            if getattr(cam, field) is not None:
                arrays[f"cam{k}_{field}"] = getattr(cam, field)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def frame_from_bytes(data: bytes, path="<bytes>") -> Frame:
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise CacheError(f"{path}: not a readable frame archive ({e})") from None
    try:
        if int(a["version"]) != FORMAT_VERSION:
            raise CacheError(f"{path}: cache format {int(a['version'])}, this code reads {FORMAT_VERSION}")
        cams = []
        for k, name in enumerate(a["camera_names"]):
            cams.append(Camera(str(name), a[f"cam{k}_image"], a[f"cam{k}_K"], a[f"cam{k}_T"],
                               semantic=a.get(f"cam{k}_semantic"), instance=a.get(f"cam{k}_instance"),
                               part=a.get(f"cam{k}_part")))
        boxes = Boxes(*(a.get(f"box_{f}") for f in BOX_FIELDS)) if "box_center" in a else None  # no attribute: ""
        return Frame(points=a["points"], features=a["features"], cameras=cams, pose=a["pose"],
                     timestamp=float(a["timestamp"]), source=str(a["source"]), labels=a.get("labels"),
                     instances=a.get("instances"), sequence=str(a["sequence"]), index=int(a["index"]),
                     feature_names=tuple(str(n) for n in a["feature_names"]), boxes=boxes)
    except KeyError as e:
        raise CacheError(f"{path}: frame archive lacks field {e}") from None


# ----------------------------------------------------------------------------- superpixels
def ids_to_png(ids: np.ndarray) -> bytes:
    ids = np.asarray(ids)
    if ids.max(initial=-1) >= 65535:
        raise ValueError(f"{int(ids.max()) + 1} superpixels do not fit a 16-bit map")
    ok, enc = cv2.imencode(".png", (ids.astype(np.int64) + 1).astype(np.uint16))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return enc.tobytes()


def ids_from_png(data: bytes, path="<bytes>") -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2:
        raise CacheError(f"{path}: not a decodable single-channel superpixel PNG")
    return img.astype(np.int32) - 1


def load_json(path, what: str, error=CacheError):
    return _load_json(path, what, error)


def read_frame(out_dir: Path, item: str) -> Frame:
    """The prepared frame `item` of one source folder (checksum verified)."""
    rec = load_json(Path(out_dir) / "done" / f"{item}.json", "done record (item not prepared?)")
    fpath = Path(out_dir) / rec["frame"]
    return frame_from_bytes(_read_verified(fpath, rec["sha256"][rec["frame"]]), fpath)


class PreparedSource(Sequence):
    """Frames of one source and split from a prepared dataset folder, in item order."""

    def __init__(self, root, split: str = "train", source: str | None = None):
        root = Path(root)
        if source is None:
            manifest = root / "manifest.json"
            if not manifest.exists():
                raise CacheError(f"{manifest}: missing; name the source explicitly or run prepare")
            names = sorted(load_json(manifest, "manifest")["sources"])
            if len(names) != 1:
                raise ValueError(f"{root} holds several sources {names}: pass source=")
            source = names[0]
        self.root, self.split, self.source = root, split, source
        self.dir = source_dir(root, source, split)
        done = self.dir / "done"
        if not done.is_dir():
            raise CacheError(f"{done}: no prepared items for {source} / {split}")
        self.items = sorted(p.stem for p in done.glob("*.json"))
        if not self.items:
            raise CacheError(f"{done}: no finished items")

    def __len__(self):
        return len(self.items)

    def record(self, i: int) -> dict:
        return load_json(self.dir / "done" / f"{self.items[i]}.json", "done record")

    def digest(self, indices=None) -> str:
        """A digest of what the items (all, or `indices`) hold: their names and the sha256 of
        every file they list. A stage trained on them keeps it in its fingerprint, so other data
        under the same config (another root, re-prepared inputs) is never taken for its own."""
        h = hashlib.sha256()
        for i in range(len(self)) if indices is None else indices:
            rec = self.record(int(i))
            h.update(json.dumps([self.items[int(i)], rec.get("sha256", {})], sort_keys=True).encode())
        return h.hexdigest()[:16]

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        return read_frame(self.dir, self.items[int(i)])

    def superpixels(self, i: int, kind: str):
        """(id maps per camera, classes per camera or None) of item i for superpixel `kind`."""
        rec = self.record(int(i))
        if kind not in rec.get("superpixels", {}):
            raise CacheError(f"{self.dir / 'done' / self.items[i]}.json: no '{kind}' superpixels prepared "
                             f"(have {sorted(rec.get('superpixels', {}))})")
        entry = rec["superpixels"][kind]
        maps = [ids_from_png(_read_verified(self.dir / f, rec["sha256"][f]), self.dir / f) for f in entry["maps"]]
        classes = None
        if entry.get("classes"):
            f = entry["classes"]
            data = _read_verified(self.dir / f, rec["sha256"][f])
            arr = np.load(io.BytesIO(data), allow_pickle=False)
            classes, offs = [], 0
            for n in entry["counts"]:
                classes.append(arr[offs:offs + n])
                offs += n
        return maps, classes

    def temporal(self, i: int):
        """(ids of item i, index of its partner item, partner's ids) or None when item i has no
        temporal partner (the last frames of a sequence). Ids: -1 = ground / noise."""
        item = self.items[int(i)]
        rec = read_temporal_record(self.dir, item)
        if rec is None:
            return None
        try:
            j = self.items.index(rec["partner"])
        except ValueError:
            raise CacheError(f"{self.dir}/temporal/{item}.json: partner {rec['partner']} is not prepared") from None
        ids, pids = read_temporal(self.dir, item, rec)
        return ids, j, pids

    def temporal_anchors(self) -> list[int]:
        """Items that have a prepared temporal partner (among this source's items)."""
        have = set(self.items)
        out = []
        for i, it in enumerate(self.items):
            if temporal_paths(self.dir, it)[1].exists() and read_temporal_record(self.dir, it)["partner"] in have:
                out.append(i)
        return out

    def stats(self) -> dict:
        path = self.dir / "stats.json"
        if not path.exists():
            raise CacheError(f"{path}: missing feature statistics (run prepare)")
        return load_json(path, "feature statistics")


# ----------------------------------------------------------------------------------- temporal
# <source>/<split>/temporal/<item>.npz (ids of the item and of its partner item) and
# <source>/<split>/temporal/<item>.json (partner, params, sha256), written last.
def temporal_paths(out_dir: Path, item: str) -> tuple[Path, Path]:
    d = Path(out_dir) / "temporal"
    return d / f"{item}.npz", d / f"{item}.json"


def write_temporal(out_dir: Path, item: str, partner: str, ids: np.ndarray, partner_ids: np.ndarray,
                   params: dict, frames: dict, seconds: float | None = None) -> None:
    """frames: sha256 of each frame the segments were computed from (a redone frame makes them
    stale); seconds: the time the segments took (the data report sums it)."""
    npz, rec = temporal_paths(out_dir, item)
    buf = io.BytesIO()
    np.savez(buf, ids=ids.astype(np.int32), partner_ids=partner_ids.astype(np.int32))
    sha = atomic_write_bytes(npz, buf.getvalue())
    atomic_write_bytes(rec, json.dumps({"partner": partner, "params": params, "sha256": sha, "frames": frames,
                                        "seconds": seconds}).encode())


def read_temporal_record(out_dir: Path, item: str) -> dict | None:
    _, rec = temporal_paths(out_dir, item)
    return load_json(rec, "temporal record") if rec.exists() else None


def read_temporal(out_dir: Path, item: str, record: dict) -> tuple[np.ndarray, np.ndarray]:
    npz, _ = temporal_paths(out_dir, item)
    with np.load(io.BytesIO(_read_verified(npz, record["sha256"])), allow_pickle=False) as z:
        return z["ids"], z["partner_ids"]
