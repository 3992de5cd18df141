"""Items of a step-indexed source built ahead in a thread, delivered in order."""
from __future__ import annotations

import queue
import threading
from typing import Callable, Iterator


def threaded(make: Callable[[int], object], start: int, stop: int, depth: int = 2) -> Iterator[tuple]:
    """Yield (step, make(step)) for start..stop-1, `depth` items ahead, built by one thread: the
    host builds the next batch while the device runs this step. An error in `make` is raised in
    the consumer, at the step it belongs to."""
    q: queue.Queue = queue.Queue(maxsize=max(1, depth))
    halt = threading.Event()

    def work():
        try:
            for s in range(start, stop):
                if halt.is_set():
                    return
                q.put((s, make(s)))
            q.put(None)
        except BaseException as e:  # noqa: BLE001 - surfaced in the consumer
            q.put(e)

    threading.Thread(target=work, daemon=True).start()
    try:
        while True:
            item = q.get()
            if item is None:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        halt.set()
