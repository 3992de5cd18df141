"""One job per workdir: an exclusive lock (filelock, an fcntl lock on Linux) held while a job
writes there. The kernel releases it when its process dies, so a killed job leaves no stale
lock behind; a second job on the same folder stops at once with a message naming the holder.
Re-entrant within a process (the main job locks, and the stages it calls lock again)."""
from __future__ import annotations

import contextlib
import os
import socket
import time
from pathlib import Path

from filelock import FileLock, Timeout

_HELD: dict = {}  # resolved lock path -> [FileLock, depth]


class WorkdirBusy(RuntimeError):
    """Another job holds the workdir."""


@contextlib.contextmanager
def hold(workdir, tag: str = ""):
    """Lock `workdir` for this process (creating it) for the duration of the block. `tag` names
    one process of a multi-process job (its processes share the workdir, each holds its lock)."""
    d = Path(workdir)
    d.mkdir(parents=True, exist_ok=True)
    path = str((d / f".lock{tag}").resolve())
    if path in _HELD:
        _HELD[path][1] += 1
        try:
            yield
        finally:
            _HELD[path][1] -= 1
        return
    lock = FileLock(path, timeout=0)
    owner = d / f".lock{tag}.owner"
    try:
        lock.acquire()
    except Timeout:
        who = owner.read_text().strip() if owner.exists() else "another process"
        raise WorkdirBusy(f"{d}: in use by another job ({who}); wait for it to finish or use another --workdir") from None
    _HELD[path] = [lock, 1]
    try:
        owner.write_text(f"pid {os.getpid()} on {socket.gethostname()}, since {time.strftime('%Y-%m-%d %H:%M:%S')}")
        yield
    finally:
        del _HELD[path]
        owner.unlink(missing_ok=True)
        lock.release()
