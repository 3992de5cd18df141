"""An implicit-GEMM sparse conv in Pallas (Triton backend): the neighbour-table conv (table.py)
without the gathered (n_out, K x Cin) operand in memory.

Forward and input gradient are one kernel: each program owns TM output rows and one tile of
output channels, and for every kernel offset that any of its rows uses it gathers its rows'
inputs at that offset by index (a gathered load), Cin tile by Cin tile, and accumulates
(TM, tk) @ (tk, tn) products in fp32 in registers (output-stationary: no atomics, so
deterministic). dx is the same kernel over the transposed table with W transposed per offset.
The weight gradient is a second kernel split over chunks of rows: program (chunk, k, tile)
sums x[table[rows, k]]^T @ dy[rows] over its chunk's rows, and XLA sums the chunks (again no
atomics). Nothing of shape (n, K x Cin) is written.

Rows are sorted by their neighbour mask (which of the K offsets they have) before tiling, so a
tile's rows share offsets and a tile skips every offset none of its rows has (the per-tile mask
is an input: Triton has no reduce_or for a jnp.any inside the kernel). `useful_fraction`
measures what that buys. compute_dtype "bfloat16" feeds bf16 x and W with fp32 accumulation.

Triton wants power-of-two blocks: channels are padded to powers of two (at least 16), the
offsets to 32 columns, the input rows to a power of two (zeros), the output rows to whole
chunks of tiles. On a CPU the kernels run in Pallas' interpreter (how the tests check them
against the dense conv); `interpret=False` lowers them for the GPU (ops.py chooses per platform
with lax.platform_dependent, so lowering for cuda from a CPU machine gets the Triton kernels).
"""
from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

TM = 64          # output rows per program
TILE_C = 64      # the largest channel tile (Cin per inner step, Cout per program)
KP = 32          # kernel offsets padded to a power of two
MAX_CHUNKS = 64  # the weight gradient's row chunks (partial sums XLA adds)


def _pow2(n: int, least: int = 1) -> int:
    return max(least, 1 << max(0, int(n - 1).bit_length()))


def _compiler_params():
    from jax.experimental.pallas import triton as plgpu

    return plgpu.CompilerParams(num_warps=4, num_stages=2)


def _layout(n_out: int):
    """(padded output rows, tiles per weight-gradient chunk, chunks): rows in whole chunks."""
    tiles = -(-max(n_out, 1) // TM)
    per_chunk = _pow2(-(-tiles // MAX_CHUNKS))
    chunks = -(-tiles // per_chunk)
    return chunks * per_chunk * TM, per_chunk, chunks


def sorted_table(table, zero_row: int):
    """(row order, the table's rows in that order padded to whole chunks with the zero row and
    to KP offsets, the per-tile mask of offsets any row of the tile has (tiles, KP) int32)."""
    n, k = table.shape
    present = table != zero_row
    code = jnp.sum(present.astype(jnp.int32) << jnp.arange(k, dtype=jnp.int32), axis=1)  # K <= 27 < 31 bits
    order = jnp.argsort(code, stable=True)
    n_pad, _, _ = _layout(n)
    ts = jnp.full((n_pad, KP), zero_row, jnp.int32).at[:n, :k].set(table[order].astype(jnp.int32))
    mask = (ts != zero_row).reshape(n_pad // TM, TM, KP).max(axis=1).astype(jnp.int32)
    return order, ts, mask


def useful_fraction(table, zero_row: int, sort: bool = True) -> float:
    """The share of the (row, offset) products a tile-skipping kernel computes that are real
    pairs: pairs / (sum over tiles of TM x offsets the tile has)."""
    import numpy as np

    t = np.asarray(table)
    present = t != zero_row
    if sort:
        code = (present.astype(np.int64) << np.arange(t.shape[1])).sum(1)
        present = present[np.argsort(code, kind="stable")]
    n_pad = -(-len(t) // TM) * TM
    p = np.zeros((n_pad, t.shape[1]), bool)
    p[: len(t)] = present
    processed = p.reshape(-1, TM, t.shape[1]).any(1).sum() * TM
    return float(present.sum() / max(processed, 1))


def _padded_x(x, ci: int, dtype):
    rows = _pow2(x.shape[0] + 1)   # the zero row x.shape[0] and the padding after it are zeros
    return jnp.zeros((rows, ci), dtype).at[: x.shape[0], : x.shape[1]].set(x.astype(dtype))


def _fwd_kernel(mask_ref, table_ref, x_ref, w_ref, o_ref, *, tk: int, n_ci: int, offsets: int):
    acc = jnp.zeros(o_ref.shape, jnp.float32)

    def offset(k, acc):
        def add(acc):
            idx = table_ref[:, k]

            def cin_tile(c, acc):
                xk = x_ref[idx, pl.ds(c * tk, tk)]              # (TM, tk): the rows' inputs at offset k
                return acc + jnp.dot(xk, w_ref[k, pl.ds(c * tk, tk), :], preferred_element_type=jnp.float32)

            return jax.lax.fori_loop(0, n_ci, cin_tile, acc)

        return jax.lax.cond(mask_ref[0, k] != 0, add, lambda a: a, acc)   # an offset no row has costs nothing

    o_ref[...] = jax.lax.fori_loop(0, offsets, offset, acc)


@dataclasses.dataclass(frozen=True)
class _Operands:
    """What both kernels start from: sizes, padded channel counts and tiles, the sorted table
    with its tile mask, and x padded to power-of-two rows and channels in the compute dtype."""
    n_out: int
    k: int
    cin: int
    cout: int
    dt: object
    ci: int
    co: int
    tk: int
    tn: int
    order: jax.Array
    ts: jax.Array
    mask: jax.Array
    xp: jax.Array

    @staticmethod
    def of(x, table, cout: int, compute_dtype) -> "_Operands":
        n_out, k = table.shape
        dt = jnp.dtype(compute_dtype)
        ci, co = _pow2(x.shape[1], 16), _pow2(cout, 16)
        order, ts, mask = sorted_table(table, x.shape[0])
        return _Operands(n_out, k, x.shape[1], cout, dt, ci, co, min(ci, TILE_C), min(co, TILE_C), order, ts, mask,
                         _padded_x(x, ci, dt))


def _apply(x, w, table, interpret: bool, compute_dtype):
    """x (n_in, Cin), w (K, Cin, Cout), table (n_out, K) -> (n_out, Cout) float32."""
    op = _Operands.of(x, table, w.shape[2], compute_dtype)
    n_pad = op.ts.shape[0]
    wp = jnp.zeros((KP, op.ci, op.co), op.dt).at[:op.k, :op.cin, :op.cout].set(w.astype(op.dt))
    out = pl.pallas_call(
        partial(_fwd_kernel, tk=op.tk, n_ci=op.ci // op.tk, offsets=op.k),
        out_shape=jax.ShapeDtypeStruct((n_pad, op.co), jnp.float32),
        grid=(n_pad // TM, op.co // op.tn),
        in_specs=[pl.BlockSpec((1, KP), lambda i, j: (i, 0)), pl.BlockSpec((TM, KP), lambda i, j: (i, 0)),
                  pl.BlockSpec(op.xp.shape, lambda i, j: (0, 0)),
                  pl.BlockSpec((KP, op.ci, op.tn), lambda i, j: (0, 0, j))],
        out_specs=pl.BlockSpec((TM, op.tn), lambda i, j: (i, j)),
        interpret=interpret,
        compiler_params=None if interpret else _compiler_params(),
    )(op.mask, op.ts, op.xp, wp)
    return jnp.zeros((op.n_out, op.cout), jnp.float32).at[op.order].set(out[:op.n_out, :op.cout])


def _wgrad_kernel(mask_ref, table_ref, x_ref, dy_ref, o_ref, *, tk: int, tn: int, n_co: int, per_chunk: int):
    k = pl.program_id(1)
    c, j = pl.program_id(2) // n_co, pl.program_id(2) % n_co
    acc = jnp.zeros((tk, tn), jnp.float32)

    def tile(t, acc):
        def add(acc):
            rows = pl.ds(t * TM, TM)
            xg = x_ref[table_ref[rows, k], pl.ds(c * tk, tk)]   # (TM, tk)
            g = dy_ref[rows, pl.ds(j * tn, tn)]                   # (TM, tn)
            return acc + jax.lax.dot_general(xg, g, (((0,), (0,)), ((), ())), preferred_element_type=jnp.float32)

        return jax.lax.cond(mask_ref[t, k] != 0, add, lambda a: a, acc)

    o_ref[...] = jax.lax.fori_loop(0, per_chunk, tile, acc).reshape(o_ref.shape)


def _wgrad(x, dy, table, interpret: bool, compute_dtype):
    """dW (K, Cin, Cout) = sum over rows o of x[table[o, k]]^T dy[o], float32."""
    op = _Operands.of(x, table, dy.shape[1], compute_dtype)
    n_pad, per_chunk, chunks = _layout(op.n_out)
    dyp = jnp.zeros((n_pad, op.co), op.dt).at[:op.n_out, :op.cout].set(dy[op.order].astype(op.dt))  # table's row order
    n_co = op.co // op.tn
    part = pl.pallas_call(
        partial(_wgrad_kernel, tk=op.tk, tn=op.tn, n_co=n_co, per_chunk=per_chunk),
        out_shape=jax.ShapeDtypeStruct((chunks, KP, op.ci, op.co), jnp.float32),
        grid=(chunks, op.k, (op.ci // op.tk) * n_co),
        in_specs=[pl.BlockSpec((per_chunk, KP), lambda r, q, t: (r, 0)),
                  pl.BlockSpec((per_chunk * TM, KP), lambda r, q, t: (r, 0)),
                  pl.BlockSpec(op.xp.shape, lambda r, q, t: (0, 0)),
                  pl.BlockSpec((per_chunk * TM, op.co), lambda r, q, t: (r, 0))],
        out_specs=pl.BlockSpec((1, 1, op.tk, op.tn), lambda r, q, t: (r, q, t // n_co, t % n_co)),
        interpret=interpret,
        compiler_params=None if interpret else _compiler_params(),
    )(op.mask, op.ts, op.xp, dyp)
    return part.sum(0)[:op.k, :op.cin, :op.cout]


@partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def pallas_conv(x, w, table, table_t, interpret=False, compute_dtype="float32"):
    """As table.table_conv: x (n_in, Cin), w (K, Cin, Cout) -> (n_out, Cout) float32."""
    return _apply(x, w, table, interpret, compute_dtype)


def _fwd(x, w, table, table_t, interpret, compute_dtype):
    return pallas_conv(x, w, table, table_t, interpret, compute_dtype), (x, w, table, table_t)


def _bwd(interpret, compute_dtype, res, dy):
    x, w, table, table_t = res
    dx = _apply(dy, jnp.swapaxes(w, 1, 2), table_t, interpret, compute_dtype).astype(x.dtype)
    dw = _wgrad(x, dy, table, interpret, compute_dtype)
    return dx, dw.astype(w.dtype), None, None


pallas_conv.defvjp(_fwd, _bwd)
