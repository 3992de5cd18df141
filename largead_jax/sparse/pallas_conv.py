"""A Pallas kernel for the neighbour-table conv (table.py): the GPU path (Triton backend) that
does not write the gathered (n_out, K, Cin) rows to memory.

Each program takes a tile of TILE output rows; it loops over the K offsets, gathers the tile's
input rows at that offset by index (the Triton lowering turns an array index into a gathered
load), skips an offset that no row of the tile has (voxels are in lexicographic (x, y, z) order,
sparse/voxelize.py, so a tile is a few runs along z and needs few of the 27 offsets; a Morton
order would group x / y neighbours too) and accumulates one (TILE, Cin) @ (Cin, Cout) product in fp32. dx is the same kernel over the
transposed table; dW is one XLA contraction per conv (a per-offset reduction).

Triton wants power-of-two block shapes: channels are padded to powers of two (at least 16) and
the input rows to a power of two, with zeros. On a CPU the kernel runs in Pallas' interpreter
(`interpret=True`), which is how the tests check it against the dense conv; it becomes a
default only on hardware where it is measured faster than the table formulation.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

TILE = 64


def _pow2(n: int, least: int = 1) -> int:
    return max(least, 1 << max(0, int(n - 1).bit_length()))


def _kernel(table_ref, x_ref, w_ref, o_ref, *, zero_row: int, offsets: int):
    acc = jnp.zeros(o_ref.shape, jnp.float32)

    def body(k, acc):
        idx = table_ref[:, k]

        def add(acc):
            xk = x_ref[idx, :]                     # gathered rows of this offset
            return acc + jnp.dot(xk, w_ref[k], preferred_element_type=jnp.float32)

        return jax.lax.cond(jnp.any(idx != zero_row), add, lambda a: a, acc)  # offsets absent from the tile cost nothing

    o_ref[...] = jax.lax.fori_loop(0, offsets, body, acc).astype(o_ref.dtype)


def _apply(x, w, table, interpret: bool):
    n_out, K = table.shape
    n_in, cin = x.shape
    cout = w.shape[2]
    ci, co = _pow2(cin, 16), _pow2(cout, 16)
    rows = _pow2(n_in + 1)
    xp = jnp.zeros((rows, ci), x.dtype).at[:n_in, :cin].set(x)       # row n_in (and after) are zeros
    wp = jnp.zeros((K, ci, co), w.dtype).at[:, :cin, :cout].set(w)
    n_pad = -(-n_out // TILE) * TILE
    tp = jnp.full((n_pad, K), n_in, jnp.int32).at[:n_out].set(table.astype(jnp.int32))
    out = pl.pallas_call(
        partial(_kernel, zero_row=n_in, offsets=K),
        out_shape=jax.ShapeDtypeStruct((n_pad, co), jnp.float32),
        grid=(n_pad // TILE,),
        in_specs=[pl.BlockSpec((TILE, K), lambda i: (i, 0)), pl.BlockSpec((rows, ci), lambda i: (0, 0)),
                  pl.BlockSpec((K, ci, co), lambda i: (0, 0, 0))],
        out_specs=pl.BlockSpec((TILE, co), lambda i: (i, 0)),
        interpret=interpret,
    )(tp, xp, wp)
    return out[:n_out, :cout]


@partial(jax.custom_vjp, nondiff_argnums=(4,))
def pallas_conv(x, w, table, table_t, interpret=False):
    """As table.table_conv: x (n_in, Cin), w (K, Cin, Cout) -> (n_out, Cout) float32."""
    return _apply(x, w, table, interpret)


def _fwd(x, w, table, table_t, interpret):
    return pallas_conv(x, w, table, table_t, interpret), (x, w, table, table_t)


def _bwd(interpret, res, dy):
    x, w, table, table_t = res
    dx = _apply(dy, jnp.swapaxes(w, 1, 2), table_t, interpret).astype(x.dtype)
    n, k = table.shape
    xz = jnp.concatenate([x, jnp.zeros((1, x.shape[1]), x.dtype)])
    g = jnp.take(xz, table, axis=0).reshape(n, k * x.shape[1])
    dw = jax.lax.dot_general(g, dy, (((0,), (0,)), ((), ())), preferred_element_type=jnp.float32)
    return dx, dw.reshape(w.shape).astype(w.dtype), None, None


pallas_conv.defvjp(_fwd, _bwd)
