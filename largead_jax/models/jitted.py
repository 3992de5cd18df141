"""One jitted init and one jitted eval-mode apply per model in a process: probing or fine-tuning
several backbones of one architecture (or resuming) then traces and compiles it once; a fresh
jax.jit per call would do it every time. Flax modules are hashable dataclasses, so equal
modules share the entry."""
from __future__ import annotations

import functools

import jax


@functools.cache
def init_and_apply(model):
    """(init(key, point_feats, batch), apply(variables, point_feats, batch)) for a module called
    as model(point_feats, batch, train)."""
    return (jax.jit(lambda k, f, b: model.init(k, f, b, train=True)),
            jax.jit(lambda v, f, b: model.apply(v, f, b, train=False)))
