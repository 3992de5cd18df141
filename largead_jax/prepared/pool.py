"""Run a function over jobs in worker processes (or inline for one worker), in job order.

Workers are forked and are told to exit when their parent dies, so a killed main process does
not leave them behind."""
from __future__ import annotations

import concurrent.futures as cf
import ctypes
import os
import signal
import sys


def die_with_parent():
    if sys.platform.startswith("linux"):  # PR_SET_PDEATHSIG: SIGTERM when the parent exits
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)
        except OSError:
            pass


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask: a job array's slot, a cgroup)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def run_jobs(fn, jobs: list, workers: int):
    """Yield fn(job) for every job, in order; `workers` > 1 spreads them over processes."""
    if workers > 1 and len(jobs) > 1:
        with cf.ProcessPoolExecutor(min(workers, len(jobs)), initializer=die_with_parent) as ex:
            yield from ex.map(fn, jobs)
    else:
        for j in jobs:
            yield fn(j)
