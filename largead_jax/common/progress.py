"""Progress bars: tqdm on a terminal; elsewhere (a log file, CI) one plain line per update, at
most one every `interval` seconds plus the last, instead of a wall of carriage returns."""
from __future__ import annotations

import os
import sys
import time

from tqdm import tqdm


class LineProgress:
    """The subset of tqdm's interface the jobs use, printing whole lines."""

    def __init__(self, total=None, desc: str = "", unit: str = "it", initial: int = 0, interval: float | None = None,
                 stream=None):
        self.total, self.desc, self.unit, self.n = total, desc, unit, int(initial)
        self.interval = float(os.environ.get("LARGEAD_PROGRESS_INTERVAL", 10.0) if interval is None else interval)
        self.stream = sys.stderr if stream is None else stream
        self.postfix, self.t0, self.last, self.printed = "", time.perf_counter(), None, None

    def set_postfix(self, **kw):
        self.postfix = ", ".join(f"{k}={v}" for k, v in kw.items())

    def update(self, n: int = 1):
        self.n += n
        now = time.perf_counter()
        if self.last is None or now - self.last >= self.interval or (self.total is not None and self.n >= self.total):
            self._line(now)

    def _line(self, now):
        self.last, self.printed = now, self.n
        of = f"/{self.total}" if self.total is not None else ""
        pct = f" ({100 * self.n / self.total:.0f}%)" if self.total else ""
        post = f", {self.postfix}" if self.postfix else ""
        print(f"{self.desc}: {self.n}{of} {self.unit}{pct}, {now - self.t0:.0f} s{post}", file=self.stream, flush=True)

    def close(self):
        if self.printed != self.n:  # the state at the end is always printed once
            self._line(time.perf_counter())


class _Iterating:
    def __init__(self, bar, iterable):
        self.bar, self.iterable = bar, iterable

    def __iter__(self):
        for x in self.iterable:
            yield x
            self.bar.update()
        self.bar.close()


def progress(iterable=None, *, total=None, desc: str = "", unit: str = "it", initial: int = 0, enabled: bool = True):
    """A bar over `iterable` (or a manual one with .update()): tqdm when stderr is a terminal, a
    LineProgress otherwise, nothing when not `enabled`."""
    if total is None and iterable is not None and hasattr(iterable, "__len__"):
        total = len(iterable)
    if not enabled or sys.stderr.isatty():
        bar = tqdm(iterable, total=total, desc=desc, unit=unit, initial=initial, disable=not enabled)
        return bar
    bar = LineProgress(total, desc, unit, initial)
    return bar if iterable is None else _Iterating(bar, iterable)
