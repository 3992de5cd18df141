"""The pretraining batch's shape rules, in one place: config_check reports them before a job
runs, and the loader refuses a config that breaks them when it is used on its own."""
from __future__ import annotations

import math

from .objective import TERMS


def _whole(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) and float(v).is_integer()


def batch_shape_problems(config) -> list[str]:
    """What is wrong with the pretraining batch's shape rules, as messages naming the key."""
    pc, lc = config.pretrain, config.loss
    if not all(_whole(v) and v >= 1 for v in (pc.batch_size, pc.num_shards)):
        return []  # reported above
    out = []
    if pc.batch_size % pc.num_shards:
        out.append(f"pretrain.batch_size {pc.batch_size} does not split into num_shards {pc.num_shards} equal shards")
    pairs = lc.tmp.enabled or lc.p2s.enabled or pc.temporal_pairs
    per = pc.batch_size // pc.num_shards
    if pairs and per % 2:
        out.append(f"pretrain.batch_size / num_shards = {per}: temporal pairs (loss.tmp, loss.p2s or "
                   "pretrain.temporal_pairs) need an even number of scans per shard")
    if pairs and not config.data.temporal.enabled:
        out.append("data.temporal.enabled: temporal pairs need the prepared temporal segments")
    shares = [s.share for s in config.data.sources.values()]
    if not all(_whole(x) or isinstance(x, float) and math.isfinite(x) for x in shares):
        return out  # a share that is no number: config_check names it
    if shares and (min(shares) < 0 or sum(shares) <= 0):
        out.append(f"data.sources.*.share: {shares} must be >= 0 with a positive sum")
    if pc.mixing == "fixed":
        draws = pc.batch_size // (2 if pairs else 1)
        if sum(shares) > 0 and any(abs(x / sum(shares) * draws - round(x / sum(shares) * draws)) > 1e-6 for x in shares):
            out.append(f"pretrain.mixing 'fixed': shares {shares} of {draws} draws per batch are not whole numbers")
    if not any(lc[t].enabled for t in TERMS) and config.job == "pretrain":
        out.append("loss: no term enabled; nothing to pretrain (job 'linear_probe' with downstream.checkpoint='random'"
                   " evaluates a random-initialised backbone)")
    return out
