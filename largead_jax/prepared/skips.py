"""Frames skipped on request (a source with on_error="skip"): counted, logged, and listed in
<source>/<split>/skipped.json."""
from __future__ import annotations

import json
import logging
from pathlib import Path

from . import cache

log = logging.getLogger(__name__)


def record_skips(out_dir: Path, skips: list, attempted, label: str) -> None:
    """Rewrite skipped.json: this run's skips, plus earlier ones of items it did not attempt
    (another shard's) and that are still not prepared; a frame fixed and re-prepared leaves it."""
    path = Path(out_dir) / "skipped.json"
    try:
        old = cache.load_json(path, "skip list") if path.exists() else []
    except cache.CacheError:
        old = []  # a damaged list is rebuilt
    tried = set(attempted)
    keep = [r for r in old if r.get("skipped") not in tried
            and not (Path(out_dir) / "done" / f"{r.get('item', '')}.json").exists()]
    merged = {r["skipped"]: r for r in keep + skips}
    if merged:
        cache.atomic_write_bytes(path, json.dumps(sorted(merged.values(), key=lambda r: r["skipped"]), indent=1).encode())
    elif path.exists():
        path.unlink()
    for r in skips:
        log.warning("%s: skipped item %d: %s", label, r["skipped"], r["error"])
    if skips:
        log.warning("%s: %d bad frames skipped (listed in %s)", label, len(skips), path)


def skipped_count(out_dir: Path) -> int:
    path = Path(out_dir) / "skipped.json"
    return len(cache.load_json(path, "skip list")) if path.exists() else 0
