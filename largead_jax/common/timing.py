"""Wall-clock timing of the benchmarks (experiments/bench_*.py): the median of repeated calls
after warm-up calls, so that compilation and first-touch allocation are not timed."""
from __future__ import annotations

import time

import numpy as np


def median_ms(fn, reps: int, warmup: int = 1) -> float:
    """Median wall time of `fn()` in milliseconds over `reps` calls, after `warmup` untimed calls
    (fn must block until its work is done, e.g. jax.block_until_ready)."""
    if reps < 1:
        raise ValueError(f"median_ms: reps must be >= 1, got {reps}")
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))
