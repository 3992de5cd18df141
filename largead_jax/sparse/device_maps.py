"""The neighbour tables built inside the jitted program from voxel coordinates (model.maps =
"device"): what an accelerator needs, so the host ships coordinates instead of 35 MB of tables
and blocks per batch, and skips the pair search that costs it 75% of a batch's build.

Every level's coordinates are sorted once by a two-word key (int32 without x64: batch and x in
one word, y and z in the other, 15 bits per coordinate as the host keys, voxelize.pack); a
neighbour is found by a vectorised binary search (lower bound, a fixed number of unrolled steps:
no loop whose trip count the host must read), as Minuet's sort + search. Shapes are the
batch's static capacities, padding rows (coords -1) sort last and match nothing. The tables
equal the host's (kernel_map.neighbour_table) entry for entry, padding included (tests).

Only the table formulations read them (table.py, pallas_conv.py): the CPU kernels need the
host's blocked pair lists, so a batch with device maps refuses them (ops.conv).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .kernel_map import OFFSETS_2, OFFSETS_3, ConvMap

_BITS = 15
_MAXC = (1 << _BITS) - 1
_PAD = np.iinfo(np.int32).max   # the key of padding rows: after every real key


def _keys(c, valid):
    hi = jnp.where(valid, (c[..., 0] << _BITS) | c[..., 1], _PAD)
    lo = jnp.where(valid, (c[..., 2] << _BITS) | c[..., 3], _PAD)
    return hi.astype(jnp.int32), lo.astype(jnp.int32)


@dataclasses.dataclass(frozen=True)
class _Index:
    hi: jnp.ndarray      # sorted keys
    lo: jnp.ndarray
    row: jnp.ndarray     # the row of each sorted key

    @staticmethod
    def of(coords, mask) -> "_Index":
        hi, lo = _keys(coords, mask)
        hi, lo, row = jax.lax.sort((hi, lo, jnp.arange(coords.shape[0], dtype=jnp.int32)), num_keys=2)
        return _Index(hi, lo, row)

    def find(self, q, qvalid, missing: int):
        """The row holding each query coordinate (…, 4), `missing` where none does."""
        qh, ql = _keys(q, qvalid)
        n = self.hi.shape[0]
        lo = jnp.zeros(qh.shape, jnp.int32)
        hi = jnp.full(qh.shape, n, jnp.int32)
        for _ in range(int(n).bit_length()):   # lower bound: first sorted key >= the query
            mid = (lo + hi) // 2
            m = jnp.minimum(mid, n - 1)
            less = (self.hi[m] < qh) | ((self.hi[m] == qh) & (self.lo[m] < ql))
            go = lo < hi
            lo = jnp.where(go & less, mid + 1, lo)
            hi = jnp.where(go & ~less, mid, hi)
        p = jnp.minimum(lo, n - 1)
        found = qvalid & (self.hi[p] == qh) & (self.lo[p] == ql)
        return jnp.where(found, self.row[p], missing).astype(jnp.int32)


def _in_range(q):
    return jnp.all((q[..., 1:] >= 0) & (q[..., 1:] <= _MAXC), axis=-1)


def submanifold_table(coords, mask, index: _Index | None = None):
    """(V, 27) int32: the row of each voxel's neighbour at each 3x3x3 offset (the centre is the
    voxel itself), V (the zero row) where there is none or the voxel is padding."""
    index = _Index.of(coords, mask) if index is None else index
    off = jnp.asarray(np.concatenate([np.zeros((27, 1), np.int64), OFFSETS_3], 1), jnp.int32)
    q = coords[:, None, :] + off[None]
    return index.find(q, mask[:, None] & _in_range(q), coords.shape[0])


def strided_tables(fine, fine_mask, coarse, coarse_mask, fine_index: _Index | None = None,
                   coarse_index: _Index | None = None):
    """The kernel-2 stride-2 map between two levels as tables: (Vc, 8) the fine row under each
    coarse voxel at each of its 8 cells (Vf where empty), and (Vf, 8) its transpose: each fine
    voxel's coarse parent at its own cell (Vc elsewhere)."""
    fine_index = _Index.of(fine, fine_mask) if fine_index is None else fine_index
    coarse_index = _Index.of(coarse, coarse_mask) if coarse_index is None else coarse_index
    off = jnp.asarray(np.concatenate([np.zeros((8, 1), np.int64), OFFSETS_2], 1), jnp.int32)
    scale = jnp.asarray([1, 2, 2, 2], jnp.int32)
    q = coarse[:, None, :] * scale + off[None]
    table = fine_index.find(q, coarse_mask[:, None] & _in_range(q), fine.shape[0])
    up = fine.at[:, 1:].set(fine[:, 1:] // 2)
    parent = coarse_index.find(up, fine_mask, coarse.shape[0])
    cell = (fine[:, 1] % 2) * 4 + (fine[:, 2] % 2) * 2 + fine[:, 3] % 2
    table_t = jnp.where(jnp.arange(8)[None] == cell[:, None], parent[:, None], coarse.shape[0]).astype(jnp.int32)
    return table, table_t


def with_device_maps(sp):
    """A SparseInput shipped with coordinates only (sub and down empty) -> the same with every
    level's 3x3x3 table and every transition's strided tables (ConvMaps without blocks)."""
    if sp.sub or not sp.coords:
        return sp
    levels = len(sp.coords)
    index = [_Index.of(c, m) for c, m in zip(sp.coords, sp.voxel_mask)]
    sub = tuple(ConvMap(None, None, None, submanifold_table(c, m, ix))
                for c, m, ix in zip(sp.coords, sp.voxel_mask, index))
    down = []
    for l in range(levels - 1):
        t, tt = strided_tables(sp.coords[l], sp.voxel_mask[l], sp.coords[l + 1], sp.voxel_mask[l + 1], index[l],
                               index[l + 1])
        down.append(ConvMap(None, None, None, t, tt))
    return dataclasses.replace(sp, sub=sub, down=tuple(down))
