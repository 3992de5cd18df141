"""One lock protocol for every folder a job writes or reads: its workdir and the prepared data.

A folder's `.lock` file is flock()ed, exclusively by a job that owns the folder (a one-process
job on its workdir, a full `prepare` on its dataset folder), shared by the jobs that may work
there side by side (the processes of one multi-process job, the shards of a sharded prepare, the
jobs that read prepared data). A tagged holder also locks `.lock<tag>` exclusively (no two
processes with one process index, no two runs of one shard). So a one-process job and a
multi-process job never run on one workdir, and nobody prepares data that another job is
reading. The kernel releases the locks when a process dies, so a killed job leaves no stale
lock; a refused job stops at once with a message naming the holders. Re-entrant within a
process (the main job locks, and the stages it calls lock again)."""
from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import time
from pathlib import Path

from .errors import ExpectedError

_HELD: dict = {}  # lock file path -> [fd, depth, exclusive]


class WorkdirBusy(ExpectedError, RuntimeError):
    """Another job holds the folder."""


def _owners(d: Path) -> str:
    who = []
    for p in sorted(d.glob(".lock*.owner")):
        try:
            who.append(p.read_text().strip())
        except OSError:
            pass
    return "; ".join(who) or "another process"


@contextlib.contextmanager
def _flock(d: Path, name: str, exclusive: bool, what: str):
    path = str((d / name).resolve())
    held = _HELD.get(path)
    if held is not None and (held[2] or not exclusive):  # already held at least as strongly
        held[1] += 1
        try:
            yield
        finally:
            held[1] -= 1
        return
    if held is not None:
        raise WorkdirBusy(f"{d}: this process holds it shared and cannot take it exclusively ({what})")
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise WorkdirBusy(f"{d}: in use by another job ({_owners(d)}); {what}") from None
    _HELD[path] = [fd, 1, exclusive]
    if exclusive:  # nobody else holds it: owner notes left by killed holders are stale
        for stale in d.glob(f"{name}.[0-9]*.owner"):
            stale.unlink(missing_ok=True)
    owner = d / f"{name}.{os.getpid()}.owner"
    try:
        owner.write_text(f"pid {os.getpid()} on {socket.gethostname()}, since {time.strftime('%Y-%m-%d %H:%M:%S')}")
        yield
    finally:
        del _HELD[path]
        owner.unlink(missing_ok=True)
        os.close(fd)  # releases the flock


@contextlib.contextmanager
def hold(folder, tag: str = "", shared: bool = False, what: str = "wait for it to finish or use another --workdir"):
    """Lock `folder` (creating it) for the block: exclusively, or `shared` with other holders;
    `tag` names one holder among the sharing ones (it locks `.lock<tag>` exclusively, and the
    folder shared). `what` is the way out the refusal suggests."""
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        stack.enter_context(_flock(d, ".lock", not (shared or tag), what))
        if tag:
            stack.enter_context(_flock(d, f".lock{tag}", True, what))
        yield


def hold_data(dataset_dir, writing: bool = False, tag: str = ""):
    """The prepared data: `writing` (a full prepare) holds it alone; a tagged writer (one shard
    of a sharded prepare, one process of a multi-process job) shares it with its kin; readers
    share it with each other, never with a full prepare."""
    return hold(dataset_dir, tag=tag, shared=not writing,
                what="wait for it to finish or point data.dataset_dir elsewhere")
