"""Files written atomically and JSON read with errors that name the file."""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path


def atomic_write_bytes(path, data: bytes) -> str:
    """Write via a temporary file in the same folder + rename (a reader never sees half a file);
    returns the sha256 of `data`."""
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(e, OSError):  # a full disk or a lost permission names the file it hit
            raise OSError(e.errno, f"writing {path}: {e.strerror or e}", str(path)) from None
        raise
    return hashlib.sha256(data).hexdigest()


def load_json(path, what: str, error=ValueError):
    """Parsed JSON of `path`; a missing or corrupted file raises `error` naming it and `what`."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise error(f"{path}: missing {what}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise error(f"{path}: corrupted {what} ({e})") from None
