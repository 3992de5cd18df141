"""What made a workdir: config parts flattened to dotted keys, a fingerprint of them, and the
keys in which two differ (for errors a user can act on)."""
from __future__ import annotations

import hashlib
import json


def flatten(tree, prefix: str = "") -> dict:
    """{"a.b": value} of a nested dict / ConfigDict (lists and tuples kept as lists)."""
    if hasattr(tree, "to_dict"):
        tree = tree.to_dict()
    out = {}
    for k, v in sorted(tree.items()):
        key = f"{prefix}{k}"
        if hasattr(v, "items"):
            out.update(flatten(v, key + "."))
        else:
            out[key] = list(v) if isinstance(v, tuple) else v
    return out


def fingerprint(flat: dict) -> str:
    return hashlib.sha256(json.dumps(flat, sort_keys=True, default=str).encode()).hexdigest()[:16]


def differences(old: dict, new: dict, limit: int = 8) -> list[str]:
    """'key: old -> new' for each key whose value differs (missing keys shown as <unset>)."""
    keys = sorted(set(old) | set(new))
    out = [f"{k}: {old.get(k, '<unset>')!r} -> {new.get(k, '<unset>')!r}" for k in keys
           if json.dumps(old.get(k), default=str) != json.dumps(new.get(k), default=str)]
    return out[:limit] + ([f"... and {len(out) - limit} more"] if len(out) > limit else [])
