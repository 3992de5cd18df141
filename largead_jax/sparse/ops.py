"""Sparse convolution and masked normalisation as pure JAX functions on padded arrays.

Features are (capacity, C) arrays whose rows beyond the real voxels are padding; a (capacity,)
bool mask tells which rows are real. Kernel maps come from kernel_map.py as device arrays.

Why a loop over blocks: on CPU a 300k x 64 gather -> matmul -> scatter done as three whole-array
ops streams every intermediate through main memory and runs the matmul at a third of its cached
rate (measured: 39 ms for 297k x 64 @ 64 x 64, 1.3 ms for 30k rows). One block per loop step
keeps the gathered rows in cache between the gather, the matmul and the scatter-add. The loops
are fori_loops over the real blocks only (a dynamic trip count). The backward pass is written
by hand (custom_vjp) so that it recomputes the gathers block by block instead of storing them,
and shares the gathered output gradient between dx and dW.

On CPU the same custom_vjp calls the native kernels of native.py instead of the loops (2-3x
faster there, see docs/sparse_conv.md); the loops remain the fallback without a compiler.

`conv` is what the layers call: one kernel map, every implementation. With
LARGEAD_SPARSE_KERNEL=auto (the default) it chooses per platform inside the traced program
(jax.lax.platform_dependent): the CPU runs the blocked map (native kernel, else the loop), GPUs
and TPUs the neighbour table (table.py: no loop, no scatter), so a program lowered for cuda on
a CPU machine already is the GPU program. native | xla | table | pallas force one everywhere.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from . import native
from .pallas_conv import pallas_conv
from .table import mirror, table_conv


# Kernel maps index rows 0..n (n = the appended zero / dump row) by construction, so the
# gathers and scatters skip XLA's bounds handling.
_IN_BOUNDS = "promise_in_bounds"
_NO_CENTRE = -1


def _pad_row(a):
    return jnp.concatenate([a, jnp.zeros((1, a.shape[1]), a.dtype)], axis=0)


def _real_blocks(offset):
    # blocks_from_pairs puts the real blocks first and pads with offset -1, so the loops run
    # over the real ones only: a bucket's padding blocks cost nothing
    return (offset >= 0).sum()


def _centre_init(x, weight, mask, num_out, centre):
    """The accumulator's start: zeros, or the centre offset as one dense matmul on the valid rows."""
    if centre == _NO_CENTRE:
        return jnp.zeros((num_out, weight.shape[-1]), x.dtype)
    return jnp.where(mask[:, None], x, 0) @ weight[centre]


def _conv_fwd_impl(x, weight, in_idx, out_idx, offset, mask, num_out, centre, use_native):
    init = _centre_init(x, weight, mask, num_out, centre)
    if use_native:
        return native.gather_gemm_scatter(init, x, weight, in_idx, out_idx, offset)
    xz = _pad_row(x)

    def body(j, acc):
        g = xz.at[in_idx[j]].get(mode=_IN_BOUNDS)
        return acc.at[out_idx[j]].add(g @ weight[offset[j]], mode=_IN_BOUNDS)  # (B, Cout) block product

    return jax.lax.fori_loop(0, _real_blocks(offset), body, _pad_row(init))[:num_out]


@partial(jax.custom_vjp, nondiff_argnums=(6, 7, 8))
def _conv(x, weight, in_idx, out_idx, offset, mask, num_out, centre, use_native):
    return _conv_fwd_impl(x, weight, in_idx, out_idx, offset, mask, num_out, centre, use_native)


def _conv_fwd(x, weight, in_idx, out_idx, offset, mask, num_out, centre, use_native):
    out = _conv_fwd_impl(x, weight, in_idx, out_idx, offset, mask, num_out, centre, use_native)
    return out, (x, weight, in_idx, out_idx, offset, mask)


def _conv_bwd(num_out, centre, use_native, res, dy):
    x, weight, in_idx, out_idx, offset, mask = res
    wt = jnp.swapaxes(weight, 1, 2)  # transposed once, not per block
    # the centre term's gradients start the accumulators (kept inside the vjp: done outside,
    # XLA fused the mask into the dots and the backward grew by a fifth)
    dx0 = _centre_init(dy, wt, mask, x.shape[0], centre)
    dw0 = jnp.zeros_like(weight)
    if centre != _NO_CENTRE:
        dw0 = dw0.at[centre].set(x.T @ jnp.where(mask[:, None], dy, 0))
    if use_native:  # dx is the same gather-GEMM-scatter with the pairs reversed
        dx = native.gather_gemm_scatter(dx0, dy, wt, out_idx, in_idx, offset)
        dw = dw0 + native.gather_outer(x, dy, in_idx, out_idx, offset, weight.shape[0])
        return dx, dw, None, None, None, None
    xz, dyz = _pad_row(x), _pad_row(dy)

    def body(j, carry):
        dx, dw = carry
        gdy = dyz.at[out_idx[j]].get(mode=_IN_BOUNDS)  # one gather serves dx and dW
        gx = xz.at[in_idx[j]].get(mode=_IN_BOUNDS)
        gw = jax.lax.dot_general(gx, gdy, (((0,), (0,)), ((), ())))
        return dx.at[in_idx[j]].add(gdy @ wt[offset[j]], mode=_IN_BOUNDS), dw.at[offset[j]].add(gw)

    dx, dw = jax.lax.fori_loop(0, _real_blocks(offset), body, (_pad_row(dx0), dw0))
    return dx[:-1], dw, None, None, None, None


_conv.defvjp(_conv_fwd, _conv_bwd)


def sparse_conv(x: jax.Array, weight: jax.Array, in_idx: jax.Array, out_idx: jax.Array, offset: jax.Array,
                num_out: int, centre_mask: jax.Array | None = None, impl: str | None = None) -> jax.Array:
    """Grouped gather-matmul-scatter over a blocked kernel map.

    x: (n_in, Cin); weight: (K, Cin, Cout); in_idx/out_idx: (nb, B) int32; offset: (nb,) int32,
    real blocks first, then padding blocks with offset -1 (as blocks_from_pairs builds them).
    Returns (num_out, Cout): out[o] = sum over pairs (i, o, k) of x[i] @ weight[k].
    Padding pairs read the appended zero row n_in and write the dropped row num_out.
    centre_mask: (n,) bool valid rows, for a submanifold map built without its centre offset
    (kernel_map.submanifold_map(with_centre=False)): the centre term x @ weight[13] is then added
    densely on the valid rows.
    impl: "native" (the C++ kernels of sparse/native.py), "xla" (a fori_loop over the blocks), or
    None: as LARGEAD_SPARSE_KERNEL says (default: native on CPU when it builds, else xla).
    """
    if impl is None:
        use_native = native.use_native(x.dtype)
    elif impl in ("native", "xla"):
        use_native = impl == "native"
        if use_native and not native.available(x.dtype):
            raise native.NativeBuildError("impl='native' needs the native kernels, float32 features and the CPU")
    else:
        raise ValueError(f"impl={impl!r}: expected 'native', 'xla' or None")
    if x.ndim != 2 or weight.ndim != 3 or weight.shape[1] != x.shape[1]:
        raise ValueError(f"sparse_conv: x {x.shape} and weight {weight.shape} do not fit: expected x (n, Cin) and "
                         "weight (K, Cin, Cout)")
    if centre_mask is None:
        return _conv(x, weight, in_idx, out_idx, offset, jnp.zeros((0,), bool), int(num_out), _NO_CENTRE, use_native)
    if x.shape[0] != num_out or weight.shape[0] != 27:
        raise ValueError("centre_mask is for 3x3x3 submanifold convs (same rows in and out)")
    return _conv(x, weight, in_idx, out_idx, offset, centre_mask, int(num_out), 13, use_native)


def sparse_conv_reference(x, weight, in_idx, out_idx, offset, num_out):
    """The same conv as three whole-array ops (gather, batched matmul, segment sum): the
    straightforward formulation, kept to test and benchmark the blocked one against."""
    g = jnp.take(_pad_row(x), in_idx, axis=0)
    w = jnp.where((offset >= 0)[:, None, None], jnp.take(weight, jnp.maximum(offset, 0), axis=0), 0)
    y = jnp.einsum("nbc,ncd->nbd", g, w)
    out = jax.ops.segment_sum(y.reshape(-1, y.shape[-1]), out_idx.reshape(-1), num_segments=num_out + 1)
    return out[:num_out]


def masked_moments(x: jax.Array, mask: jax.Array, axis_names: tuple = ()):
    """Mean and (biased) variance over the rows where mask is True.

    axis_names: mapped axes (vmap / shard_map names) to reduce over as well, so that batch norm
    sees the statistics of the global batch whatever its split over shards and devices.
    """
    m = mask.astype(x.dtype)[:, None]
    red = (lambda v: jax.lax.psum(v, axis_names)) if axis_names else (lambda v: v)
    n = jnp.maximum(red(m.sum()), 1.0)
    mean = red((x * m).sum(0)) / n
    var = red((((x - mean) * m) ** 2).sum(0)) / n
    return mean, var


def segment_mean_rows(values: jax.Array, ids: jax.Array, num: int) -> jax.Array:
    """Mean of `values` rows per id in [0, num); ids outside that range are ignored."""
    ok = (ids >= 0) & (ids < num)
    safe = jnp.where(ok, ids, num)
    s = jax.ops.segment_sum(jnp.where(ok[:, None], values, 0), safe, num_segments=num + 1)[:num]
    c = jax.ops.segment_sum(ok.astype(values.dtype), safe, num_segments=num + 1)[:num]
    return s / jnp.maximum(c, 1.0)[:, None]


IMPLS = ("auto", "native", "xla", "table", "pallas")


def conv(x: jax.Array, weight: jax.Array, m, num_out: int, transposed: bool = False, centre_mask=None,
         impl: str | None = None, compute_dtype: str = "float32") -> jax.Array:
    """x through the ConvMap m (sparse/kernel_map.py): a 3x3x3 map (centre_mask = the valid rows: the
    blocked map leaves the centre offset to a dense matmul), a stride-2 map, or (transposed) a
    stride-2 map reversed. impl: None = LARGEAD_SPARSE_KERNEL. compute_dtype "bfloat16" applies
    to the table and Pallas formulations (the CPU kernels are fp32)."""
    choice = native.mode() if impl is None else impl
    if choice not in IMPLS:
        raise ValueError(f"impl={choice!r}: expected one of {IMPLS}")
    if m.in_idx is None:   # tables built on the device (device_maps.py): no blocked pair lists
        if choice in ("native", "xla"):
            raise ValueError(f"sparse kernel {choice!r} needs the host's kernel maps; this batch has tables built on "
                             "the device (model.maps='device'): use model.sparse_kernel 'table' or 'pallas', or "
                             "model.maps='host'")
        choice = "table" if choice == "auto" else choice
    i, o = (m.out_idx, m.in_idx) if transposed else (m.in_idx, m.out_idx)
    if m.table_t is None:  # a 3x3x3 map: its transpose is its mirror
        t, tt = m.table, mirror(m.table)
    else:
        t, tt = (m.table_t, m.table) if transposed else (m.table, m.table_t)

    def blocked(name):
        return sparse_conv(x, weight, i, o, m.offset, num_out, centre_mask, impl=name)

    if choice in ("native", "xla"):
        return blocked(choice)
    if choice == "table":
        return table_conv(x, weight, t, tt, compute_dtype)
    if choice == "pallas":  # the interpreter on a CPU, Triton elsewhere: chosen when lowering, not tracing
        return jax.lax.platform_dependent(x, weight, cpu=lambda x, w: pallas_conv(x, w, t, tt, True, compute_dtype),
                                          default=lambda x, w: pallas_conv(x, w, t, tt, False, compute_dtype))
    cpu = "native" if native.available(x.dtype) else "xla"
    return jax.lax.platform_dependent(x, weight, cpu=lambda x, w: blocked(cpu),
                                      default=lambda x, w: table_conv(x, w, t, tt, compute_dtype))
