"""Import vision-foundation-model masks into one superpixel id map per image.

Id maps are int32 with -1 for "no superpixel" (pixels no mask covers); on disk they are
16-bit PNGs holding id + 1 (cache.py), so there is no wrap-around at 255 ids and id 0 of a real
mask never means background (the two pitfalls of uint8 maps).
"""
from __future__ import annotations

import numpy as np


_MAX_CHARS = 7  # chars of one compressed count: 35 bits, beyond MAX_PIXELS (26 bits)


def _counts_from_string(s: str) -> list[int]:
    """COCO's compressed RLE string (LEB128-like, 5 bits per char, deltas from two back). Each
    char must be one of the 64 that encode, and a count at most _MAX_CHARS long."""
    counts, p = [], 0
    while p < len(s):
        x, k, more = 0, 0, True
        while more:
            if p >= len(s) or k >= _MAX_CHARS:
                raise ValueError(f"compressed RLE counts: a count {'ends early' if p >= len(s) else 'is too long'} "
                                 f"at char {p}")
            c = ord(s[p]) - 48
            if not 0 <= c < 64:
                raise ValueError(f"compressed RLE counts: char {s[p]!r} at {p} is not an RLE char")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


MAX_MASKS = 65534          # ids are stored as 16-bit id + 1
MAX_PIXELS = 50_000_000


def decode_rle(rle: dict, hw: tuple[int, int] | None = None) -> np.ndarray:
    """A COCO / SAM RLE ({"size": [h, w], "counts": list or compressed str}) -> (h, w) bool.

    Counts run over the column-major (Fortran) flattening and start with a run of zeros. The
    size is checked (against `hw`, the image's, and MAX_PIXELS) before anything is allocated.
    """
    try:
        h, w = (int(v) for v in rle["size"])
        counts = rle["counts"]
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"RLE must have 'size' [h, w] and 'counts': {e}") from None
    if h <= 0 or w <= 0 or h * w > MAX_PIXELS:
        raise ValueError(f"RLE size {h}x{w} is not a plausible image")
    if hw is not None and (h, w) != tuple(hw):
        raise ValueError(f"RLE size {h}x{w} differs from the image {tuple(hw)}")
    if isinstance(counts, bytes):
        counts = counts.decode("ascii")
    if isinstance(counts, str):
        counts = _counts_from_string(counts)
    counts = _checked_counts(counts, h * w)
    values = np.arange(len(counts)) % 2 == 1
    flat = np.repeat(values, counts)
    return flat.reshape((w, h)).T.copy()


def _checked_counts(counts, n: int) -> np.ndarray:
    """The counts as int64 once each is an integer in 0..n and they sum to n, in Python's exact
    integers: an int64 sum wraps (four runs of 2**62 plus n sum to n), and np.repeat would then
    write past the mask it allocated."""
    if not isinstance(counts, (list, tuple, np.ndarray)):
        raise ValueError(f"RLE counts must be a list or a compressed string, got {type(counts).__name__}")
    if len(counts) > n + 1:
        raise ValueError(f"{len(counts)} RLE counts for {n} pixels")
    total = 0
    for k, c in enumerate(counts.tolist() if isinstance(counts, np.ndarray) else counts):
        if isinstance(c, bool) or not isinstance(c, int):
            raise ValueError(f"RLE count {k} is {c!r}, not an integer")
        if not 0 <= c <= n:
            raise ValueError(f"RLE count {k} is {c}, outside 0..{n} (h*w)")
        total += c
    if total != n:
        raise ValueError(f"RLE counts sum to {total}, expected h*w = {n}")
    return np.asarray(counts, dtype=np.int64)


def encode_rle(mask: np.ndarray) -> dict:
    """Uncompressed RLE of a bool mask (column-major, starting with zeros): decode_rle's inverse."""
    flat = np.asarray(mask, bool).T.ravel()
    change = np.nonzero(np.diff(flat.astype(np.int8)))[0] + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat.size and flat[0]:
        counts = [0] + counts
    return {"size": list(mask.shape), "counts": counts}


def sam_masks_to_ids(masks: list, hw: tuple[int, int] | None = None) -> np.ndarray:
    """SAM automatic-mask-generator output -> (H, W) int32 ids, -1 where no mask covers.

    Masks are painted largest first so smaller (finer) masks overwrite larger ones; the ids of
    the masks that stay visible are then renumbered 0..M-1 in painting order.
    """
    if not isinstance(masks, list):
        raise ValueError(f"a SAM mask list is a JSON list, got {type(masks).__name__}")
    if len(masks) > MAX_MASKS:
        raise ValueError(f"{len(masks)} masks do not fit 16-bit superpixel ids (at most {MAX_MASKS})")
    decoded = []
    for k, m in enumerate(masks):
        seg = m["segmentation"] if isinstance(m, dict) else m
        mask = decode_rle(seg, hw) if isinstance(seg, dict) else np.asarray(seg, bool)
        if mask.ndim != 2:
            raise ValueError(f"mask {k}: segmentation must be 2-D, got {mask.shape}")
        if hw is None:
            hw = mask.shape
        if mask.shape != tuple(hw):
            raise ValueError(f"mask {k}: shape {mask.shape} differs from the image {tuple(hw)}")
        area = int(m.get("area", mask.sum())) if isinstance(m, dict) else int(mask.sum())
        decoded.append((area, k, mask))
    if hw is None:
        raise ValueError("no masks and no image size given")
    ids = np.full(hw, -1, np.int64)
    for rank, (_, _, mask) in enumerate(sorted(decoded, key=lambda a: (-a[0], a[1]))):
        ids[mask] = rank
    return _renumber(ids)


def panoptic_to_ids(id_map: np.ndarray, segments_info: list | None = None, void_ids=(0,)):
    """SEEM / OpenSeeD / X-Decoder panoptic output -> (ids (H,W) int32, class per id or None).

    id_map: (H, W) integer segment ids; `void_ids` mark unlabelled pixels (-> -1).
    segments_info: optional list of {"id": int, "category_id": int}.
    """
    id_map = np.asarray(id_map)
    if id_map.ndim != 2 or id_map.size == 0:
        raise ValueError(f"panoptic id map must be a non-empty 2-D array, got {id_map.shape}")
    raw = id_map.astype(np.int64)
    raw = np.where(np.isin(raw, np.asarray(void_ids, np.int64)), -1, raw)
    uniq = np.unique(raw[raw >= 0])
    ids = np.where(raw >= 0, np.searchsorted(uniq, raw), -1).astype(np.int32)
    if segments_info is None:
        return ids, None
    cat = {int(s["id"]): int(s["category_id"]) for s in segments_info}
    missing = [int(u) for u in uniq if int(u) not in cat]
    if missing:
        raise ValueError(f"panoptic segment ids {missing[:5]} have no entry in segments_info")
    return ids, np.array([cat[int(u)] for u in uniq], np.int32)


def _renumber(ids: np.ndarray) -> np.ndarray:
    uniq = np.unique(ids[ids >= 0])
    out = np.where(ids >= 0, np.searchsorted(uniq, ids), -1)
    return out.astype(np.int32)
