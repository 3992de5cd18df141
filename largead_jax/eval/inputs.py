"""What a downstream model reads from one scan: normalised features and the padded sparse batch."""
from __future__ import annotations

import jax.numpy as jnp

from ..sparse.batch import build_batch, point_features


def sparse_inputs(mc, points, feats):
    """(point features with the occupancy channel, batch dict) of one scan, padded to a bucket."""
    sb = build_batch([points], levels=mc.levels, grid=mc.grid, voxel_size=tuple(mc.voxel_size),
                     buckets=tuple(mc.probe_buckets))
    return jnp.asarray(point_features(feats, sb.capacity.points)), {k: jnp.asarray(v) for k, v in sb.as_dict().items()}
