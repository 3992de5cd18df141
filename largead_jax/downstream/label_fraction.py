"""Few-shot label fractions as SLidR's fine-tuning splits take them: keep every k-th training
scene (nuScenes: scenes in table order, every keyframe of a kept scene) or
every k-th scan (KITTI style), k = 100 / percent (1% -> 100, 5% -> 20, 10% -> 10, 25% -> 4).
A percent whose 100 / percent is not a whole number (75%, 40%, 30%) takes round(n * percent / 100)
of the n units, spread evenly from the first (rounding k would take 100%, 50%, 34%); the record
says the fraction taken."""
from __future__ import annotations

import math

FRACTIONS = (1, 5, 10, 25, 100)


def fraction_subset(items, percent: float, mode: str = "scenes") -> tuple[list[int], dict]:
    """(indices into `items`, a record of the choice). items: prepared item names
    `<sequence>_<index:06d>` in table order (sorted); scenes are walked in sorted order and the
    first is always kept, so even 1% of a small dataset keeps one scene."""
    if not 0 < float(percent) <= 100:
        raise ValueError(f"label fraction must be in (0, 100] percent, got {percent}")
    q = 100.0 / float(percent)
    k = int(round(q)) if math.isclose(q, round(q), rel_tol=1e-9) else None  # every k-th, or spread
    items = list(items)

    def pick(units):
        if k is not None:
            return units[::k]
        m = max(1, int(round(len(units) * float(percent) / 100.0)))
        return [units[j * len(units) // m] for j in range(m)]

    if mode == "scenes":
        seqs = sorted({it.rsplit("_", 1)[0] for it in items})
        kept = set(pick(seqs))
        idx = [i for i, it in enumerate(items) if it.rsplit("_", 1)[0] in kept]
        rec = {"scenes_kept": sorted(kept), "scenes_total": len(seqs)}
        taken = len(kept) / max(len(seqs), 1)
    elif mode == "scans":
        idx = pick(list(range(len(items))))
        rec = {}
        taken = len(idx) / max(len(items), 1)
    else:
        raise ValueError(f"label fraction mode {mode!r}: 'scenes' (nuScenes) or 'scans' (KITTI)")
    return idx, {"percent": float(percent), "k": k, "mode": mode, "frames": len(idx), "frames_total": len(items),
                 "percent_taken": 100.0 * taken, **rec}
