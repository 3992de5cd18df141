"""Kernel maps from a hash grid (host, numpy int64 keys, sort + searchsorted).

A kernel map lists the (input row, output row) pairs of a convolution, grouped by kernel
offset, in blocks of `block` pairs that share one offset. The conv (ops.py) then does, per
block, one gather, one small matmul with that offset's weight, and one scatter-add: a grouped
GEMM over the real pairs only (a surface-like scan has ~8 of 27 neighbours), with no loop
over offsets in the traced program, so compile time does not grow with the kernel size.

Padding pairs point at input row `n_in` (a zero row the conv appends) and output row `n_out`
(a dump row it drops), so they read zeros and write nowhere.

Maps are built once per batch on the host, inside the loader's prefetch thread: numpy has int64
keys and `np.unique`, and the build overlaps the previous train step (see bench_sparse_conv.py
for its cost next to the conv's).
"""
from __future__ import annotations

import dataclasses
import itertools
from typing import Any

import jax
import numpy as np

from ..common.errors import ExpectedError
from .voxelize import key_step, pack

OFFSETS_3 = np.array(list(itertools.product((-1, 0, 1), repeat=3)), np.int64)   # 27, centre = 13
OFFSETS_2 = np.array(list(itertools.product((0, 1), repeat=3)), np.int64)       # 8 (stride-2 cells)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ConvMap:
    """One kernel map as the conv reads it (the device part of a KernelMap): pairs in blocks sharing an offset."""

    in_idx: Any    # (nb, B) int32 input rows, padding -> the zero row n_in
    out_idx: Any   # (nb, B) int32 output rows, padding -> the dropped row n_out
    offset: Any    # (nb,) int32 kernel offset of each block; -1 = a padding block (skipped)
    table: Any     # (n_out, K) int32 input row of each output at each offset (absent -> n_in); the
                   # 3x3x3 map's includes the centre
    table_t: Any = None  # (n_in, K) int32 the transposed table (stride-2 maps: each fine voxel's parent);
                         # None for the 3x3x3 map, whose transpose is its mirror table[:, ::-1]


@dataclasses.dataclass
class KernelMap:
    in_idx: np.ndarray    # (nb, block) int32
    out_idx: np.ndarray   # (nb, block) int32
    offset: np.ndarray    # (nb,) int32 kernel offset of each block, -1 for all-padding blocks
    pairs: int            # real pairs (the rest is padding)
    table: np.ndarray | None = None    # (n_out, K) int32 neighbour table (table.py), absent -> n_in
    table_t: np.ndarray | None = None  # (n_in, K) int32 its transpose; None where mirroring gives it

    @property
    def num_blocks(self) -> int:
        return int(self.offset.shape[0])

    def conv_map(self) -> ConvMap:
        """The map as the conv reads it (the device part: no pair count)."""
        return ConvMap(self.in_idx, self.out_idx, self.offset, self.table, self.table_t)

    def transpose(self) -> "KernelMap":
        """The same pairs with input and output swapped (transposed conv from a strided map)."""
        return KernelMap(self.out_idx, self.in_idx, self.offset, self.pairs, self.table_t, self.table)


class CapacityError(ExpectedError, ValueError):
    """A batch needs more voxels / pairs / blocks than the capacity it was given."""


def blocks_from_pairs(in_idx, out_idx, offset, num_offsets, block, n_in, n_out, num_blocks=None) -> KernelMap:
    """Group pairs by offset into blocks of `block`, padded; optionally pad to `num_blocks`."""
    # submanifold_pairs gives that order, and conv_pairs on sorted voxels: the sort would be the identity
    if not _sorted_by(offset, out_idx):
        order = np.lexsort((out_idx, offset))  # by offset, then output row (scatter locality)
        in_idx, out_idx, offset = in_idx[order], out_idx[order], offset[order]
    counts = np.bincount(offset, minlength=num_offsets)
    nb_per = -(-counts // block)
    total = int(nb_per.sum())
    if num_blocks is None:
        num_blocks = total
    if total > num_blocks:
        raise CapacityError(f"kernel map needs {total} blocks of {block} pairs, capacity is {num_blocks}")
    bi = np.full((num_blocks, block), n_in, np.int32)
    bo = np.full((num_blocks, block), n_out, np.int32)
    boff = np.full(num_blocks, -1, np.int32)  # -1: an all-padding block the conv skips
    start_blk = np.concatenate([[0], np.cumsum(nb_per)[:-1]])
    start_pair = np.concatenate([[0], np.cumsum(counts)[:-1]])
    # position of each pair inside the flat (num_blocks * block) layout
    rank = np.arange(len(offset)) - start_pair[offset]
    flat = start_blk[offset] * block + rank
    bi.reshape(-1)[flat] = in_idx
    bo.reshape(-1)[flat] = out_idx
    boff[:total] = np.repeat(np.arange(num_offsets), nb_per)
    return KernelMap(bi, bo, boff, int(len(offset)))


def _sorted_by(major, minor) -> bool:
    """Whether the pairs are in (major, minor) order already (ties in input order, as lexsort keeps them)."""
    major, minor = np.asarray(major), np.asarray(minor)
    dm = np.diff(major.astype(np.int64))
    return bool(((dm > 0) | ((dm == 0) & (np.diff(minor.astype(np.int64)) >= 0))).all())


def neighbour_table(in_idx, out_idx, offset, num_offsets: int, n_in: int, n_out: int) -> np.ndarray:
    """(n_out, K) int32: table[o, k] = the input row of output o at offset k, n_in (the zero row
    the conv appends) where there is none. The accelerator formulation of a conv (table.py) is
    one gather through it and one matmul; each (o, k) has at most one input, so no reduction."""
    t = np.full((n_out, num_offsets), n_in, np.int32)
    t[np.asarray(out_idx, np.int64), np.asarray(offset, np.int64)] = in_idx
    return t


def submanifold_pairs(coords4: np.ndarray):
    """(in, out, offset) pairs of a 3x3x3 submanifold conv on voxels `coords4` (V, 4), in
    (offset, out) order, the order the blocks keep.

    Neighbour keys are each voxel's key plus the offset's key step (key_step): equal to packing
    the neighbour's coordinates, as no field leaves its bits (checked once on the bounding box,
    as packing every neighbour would). Queries go offset by offset: each offset's keys keep the
    voxels' order, sorted when the voxels are (they are, from np.unique), so searchsorted walks
    the sorted keys forward instead of jumping."""
    c = np.asarray(coords4, np.int64) + np.array([0, 1, 1, 1])  # keep neighbour keys >= 0
    keys = pack(c)
    if len(c):
        pack(np.stack([c.min(0) - [0, 1, 1, 1], c.max(0) + [0, 1, 1, 1]]))  # the neighbours' key range
    order = np.argsort(keys, kind="stable")
    sk = keys[order]
    nk = key_step(OFFSETS_3)[:, None] + keys[None, :]                        # (27, V)
    pos = np.minimum(np.searchsorted(sk, nk), len(sk) - 1)
    found = sk[pos] == nk
    k, out_row = np.nonzero(found)
    return order[pos[k, out_row]], out_row, k


CENTRE = 13


def submanifold_map(coords4, block: int, num_blocks=None, n_in=None, with_centre: bool = True) -> KernelMap:
    """with_centre=False leaves out the centre offset (every voxel with itself): the conv then
    does that term as one dense matmul (`sparse_conv(..., centre_mask=...)`), which needs no
    gather or scatter and saves a ninth of the pairs."""
    n = len(coords4) if n_in is None else n_in
    i, o, k = submanifold_pairs(coords4)
    if not with_centre:
        keep = k != CENTRE
        i, o, k = i[keep], o[keep], k[keep]
    return blocks_from_pairs(i, o, k, 27, block, n, n, num_blocks)


def downsample(coords4: np.ndarray):
    """Stride-2 coarsening: (coarse coords (V', 4), pairs (in, out, offset in 0..7))."""
    c = np.asarray(coords4, np.int64)
    coarse = c.copy()
    coarse[:, 1:] //= 2
    uniq, inv = np.unique(pack(coarse), return_inverse=True)
    from .voxelize import unpack

    off = c[:, 1:] - 2 * coarse[:, 1:]
    k = off[:, 0] * 4 + off[:, 1] * 2 + off[:, 2]
    return unpack(uniq), (np.arange(len(c)), inv.reshape(-1), k)


def strided_map(coords4, block: int, num_blocks=None, n_in=None, n_out=None):
    """(coarse coords, KernelMap of the kernel-2 stride-2 conv from coords4 to them)."""
    coarse, (i, o, k) = downsample(coords4)
    m = blocks_from_pairs(i, o, k, 8, block, len(coords4) if n_in is None else n_in,
                          len(coarse) if n_out is None else n_out, num_blocks)
    return coarse, m


def conv_pairs(coords4, kernel, stride, padding, out_shape):
    """A general (non-submanifold) sparse conv in spconv's SparseConv3d rule, spatial axes as the
    coordinates' columns 1..3: output o reads input p = o * stride - padding + k for kernel index
    k (cross-correlation, as a dense conv), and every output inside `out_shape` that reads at
    least one active input is active. Returns (output coords (V', 4) sorted, pairs (in, out, k)
    with k the row-major index over the kernel's three axes, in (k, in) order: (k, out) order too
    when the voxels are sorted, as one tap maps sorted inputs to sorted outputs).

    The rule is separable: a tap reaches an output iff it does on each axis, so each axis is
    solved on its own (V x kernel) and only the boolean product spans the whole kernel."""
    from .voxelize import unpack

    c = np.asarray(coords4, np.int64)
    kernel, stride, padding, shape = (np.broadcast_to(np.asarray(v, np.int64), (3,))
                                      for v in (kernel, stride, padding, out_shape))
    oa, oka = [], []
    for a in range(3):
        num = c[None, :, 1 + a] + padding[a] - np.arange(kernel[a])[:, None]   # (k_a, V): o * stride
        o = num // stride[a]
        oa.append(o)
        oka.append((num % stride[a] == 0) & (o >= 0) & (o < shape[a]))
    ok = oka[0][:, None, None] & oka[1][None, :, None] & oka[2][None, None, :]  # (k0, k1, k2, V)
    k, i = np.nonzero(ok.reshape(int(np.prod(kernel)), len(c)))
    t0, t1, t2 = np.unravel_index(k, tuple(int(v) for v in kernel))
    oc = np.stack([c[i, 0], oa[0][t0, i], oa[1][t1, i], oa[2][t2, i]], axis=1)
    uniq, inv = np.unique(pack(oc), return_inverse=True)
    return unpack(uniq), (i, inv.reshape(-1), k)


def conv_out_shape(in_shape, kernel, stride, padding):
    """Spatial size after a strided conv: floor((n + 2 p - k) / s) + 1 per axis (spconv, torch)."""
    n, k, s, p = (np.broadcast_to(np.asarray(v, np.int64), (3,)) for v in (in_shape, kernel, stride, padding))
    return tuple(int(v) for v in (n + 2 * p - k) // s + 1)
