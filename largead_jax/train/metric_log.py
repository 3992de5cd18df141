"""Training metrics: one JSON object per logged step in `metrics.jsonl` (the record that resumed
runs trim and the loss-curve picture reads) and, when the optional `tensorboard` extra is
installed (tensorboardX), the same scalars as TensorBoard event files beside it, as the flax
examples write them."""
from __future__ import annotations

import json
import logging
import numbers
from pathlib import Path

from ..common.errors import ExpectedError

log = logging.getLogger(__name__)


class MetricLog:
    """enabled=False (the other processes of a multi-process job) writes nothing."""

    def __init__(self, path, tensorboard_dir=None, enabled: bool = True):
        self.path = Path(path)
        self.f, self.tb = None, None
        if not enabled:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.f = open(self.path, "a")
        if tensorboard_dir is not None:
            try:
                from tensorboardX import SummaryWriter
            except ImportError:
                log.info("tensorboardX not installed: metrics go to %s only (pip install 'largead_jax[tensorboard]')",
                         self.path)
            else:
                self.tb = SummaryWriter(str(tensorboard_dir))

    def write(self, record: dict) -> None:
        """record: {"step": int, name: value, ...}; numbers also go to TensorBoard."""
        if self.f is None:
            return
        self.f.write(json.dumps(record) + "\n")
        self.f.flush()
        if self.tb is not None:
            for k, v in record.items():
                if k != "step" and isinstance(v, numbers.Real) and not isinstance(v, bool):
                    self.tb.add_scalar(k, float(v), int(record["step"]))
            self.tb.flush()

    def close(self):
        if self.f is not None:
            self.f.close()
        if self.tb is not None:
            self.tb.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class MetricsFileError(ExpectedError, ValueError):
    """A metrics.jsonl line other than the last does not parse: damage, not a cut write."""


def read_metrics(path) -> list[dict]:
    """The records of a metrics.jsonl, in order. A last line cut short (a kill or a full disk in
    mid-write) is dropped with a warning; it is logged again when its step reruns. A damaged
    line before it is an error naming the file and the line."""
    p = Path(path)
    if not p.exists():
        return []
    lines = p.read_text(errors="replace").splitlines()
    out = []
    for k, ln in enumerate(lines):
        if not ln.strip():
            continue
        try:
            rec = json.loads(ln)
            if not isinstance(rec, dict) or not isinstance(rec.get("step"), int):
                raise ValueError("not a record with an integer step")
        except ValueError as e:
            if k == len(lines) - 1:
                log.warning("%s: dropped its last line, cut short (%s)", p, e)
                continue
            raise MetricsFileError(f"{p}: line {k + 1} is not a metrics record ({e}); remove the file to start "
                                   "the log anew") from None
        out.append(rec)
    return out
