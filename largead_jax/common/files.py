"""Files written atomically, and files read only when they are regular files of a plausible
size (a directory, a pipe, a device or a file that never ends is refused before it is opened),
with errors that name the file."""
from __future__ import annotations

import hashlib
import json
import os
import stat
import tempfile
from pathlib import Path

MAX_FILE_BYTES = 1 << 30    # a scan, a label file, an image, a mask: more is not one frame's file
MAX_TABLE_BYTES = 8 << 30   # a metadata table (nuScenes' sample_data.json of the full set is ~1 GiB)


def checked_file(path, what: str, error=ValueError, limit: int = MAX_FILE_BYTES) -> Path:
    """`path` if it is a regular file of at most `limit` bytes, else `error` naming it."""
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise error(f"{path}: missing {what}") from None
    except OSError as e:
        raise error(f"{path}: unreadable {what} ({e.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{path}: {what} is not a regular file")
    if st.st_size > limit:
        raise error(f"{path}: {st.st_size} bytes is too large for a {what} (at most {limit})")
    return path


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


def write_result(workdir, result: dict, name: str = "eval.json") -> Path:
    """A job's result as WORKDIR/NAME: indented JSON, numpy scalars and arrays as plain numbers,
    written atomically (a killed job leaves the previous file or the new one, never half)."""
    def plain(v):
        if hasattr(v, "tolist"):  # numpy scalars and arrays
            return v.tolist()
        raise TypeError(f"{type(v).__name__} in a result is not JSON")

    path = Path(workdir) / name
    atomic_write_bytes(path, json.dumps(result, indent=1, default=plain).encode())
    return path


def load_json(path, what: str, error=ValueError, limit: int = MAX_TABLE_BYTES):
    """Parsed JSON of `path`; a missing, oversized or corrupted file raises `error` naming it."""
    path = checked_file(path, what, error, limit)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{path}: missing {what}") from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise error(f"{path}: corrupted {what} ({type(e).__name__}: {e})") from None
