"""Few-shot label fractions as SLidR's fine-tuning splits take them: keep every k-th training
scene (nuScenes: scenes in table order, every keyframe of a kept scene) or
every k-th scan (KITTI style), k = 100 / percent (1% -> 100, 5% -> 20, 10% -> 10, 25% -> 4)."""
from __future__ import annotations

FRACTIONS = (1, 5, 10, 25, 100)


def fraction_subset(items, percent: float, mode: str = "scenes") -> tuple[list[int], dict]:
    """(indices into `items`, a record of the choice). items: prepared item names
    `<sequence>_<index:06d>` in table order (sorted); scenes are walked in sorted order and the
    first is always kept, so even 1% of a small dataset keeps one scene."""
    if not 0 < float(percent) <= 100:
        raise ValueError(f"label fraction must be in (0, 100] percent, got {percent}")
    k = max(1, int(round(100.0 / float(percent))))
    items = list(items)
    if mode == "scenes":
        seqs = sorted({it.rsplit("_", 1)[0] for it in items})
        kept = set(seqs[::k])
        idx = [i for i, it in enumerate(items) if it.rsplit("_", 1)[0] in kept]
        rec = {"scenes_kept": sorted(kept), "scenes_total": len(seqs)}
    elif mode == "scans":
        idx = list(range(len(items)))[::k]
        rec = {}
    else:
        raise ValueError(f"label fraction mode {mode!r}: 'scenes' (nuScenes) or 'scans' (KITTI)")
    return idx, {"percent": float(percent), "k": k, "mode": mode, "frames": len(idx), "frames_total": len(items), **rec}
