"""A request that every training loop of this process stop at its next step boundary, saving a
checkpoint of that step first, so that a later run resumes it without losing a step: what a
sitting's deadline asks of a long experiment (experiments/downstream_evidence.py sets it from a
timer thread). A request stays until `clear()`; loops that start after it stop after one step."""
from __future__ import annotations

import threading

_REQUESTED = threading.Event()


class StopRequested(Exception):
    """A training loop stopped on request after `step`; its checkpoint at that step resumes it."""

    def __init__(self, message: str, step: int):
        super().__init__(message)
        self.step = step


def request_stop() -> None:
    _REQUESTED.set()


def stop_requested() -> bool:
    return _REQUESTED.is_set()


def clear() -> None:
    _REQUESTED.clear()
