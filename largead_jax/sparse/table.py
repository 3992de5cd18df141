"""The accelerator formulation of the sparse conv: a neighbour table, one gather, one matmul.

For each output row o and kernel offset k, table[o, k] is the input row that o reads at k (the
appended zero row where there is none), so

    out = gather(x, table).reshape(n_out, K * Cin) @ W.reshape(K * Cin, Cout)

dx is the same with the transposed table (a 3x3x3 map's transpose is its mirror table[:, ::-1];
a stride-2 map's is each fine voxel's parent) and W transposed per offset; dW is one
contraction of the gathered inputs with dy. A fixed, small number of large ops per conv, no
loop whose trip count the host must read, no scatter (so no atomics: deterministic), which is
what GPUs and TPUs run well. The CPU keeps the native gather-GEMM-scatter kernel
(native.py): there a 27 x Cin gathered row per output costs more memory traffic than it saves.

compute_dtype "bfloat16" gathers and multiplies in bf16 with fp32 accumulation (the outputs,
gradients and batch norm stay fp32).
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp


def _acc(dtype):
    # bf16 products accumulate in fp32; fp32 (and fp64, in the tests' x64 checks) in their own
    return jnp.promote_types(dtype, jnp.float32)


def _gather(x, table, dtype):
    xz = jnp.concatenate([x.astype(dtype), jnp.zeros((1, x.shape[1]), dtype)], axis=0)
    return xz.at[table].get(mode="promise_in_bounds")  # (n_out, K, C); table entries index 0..n_in


def _apply(x, w, table, dtype):
    n, k = table.shape
    g = _gather(x, table, dtype).reshape(n, k * x.shape[1])
    return jax.lax.dot(g, w.reshape(k * w.shape[1], w.shape[2]).astype(dtype),
                   preferred_element_type=_acc(dtype))


@partial(jax.custom_vjp, nondiff_argnums=(4,))
def table_conv(x, w, table, table_t, compute_dtype="float32"):
    """x (n_in, Cin), w (K, Cin, Cout), table (n_out, K), table_t (n_in, K) -> (n_out, Cout) float32."""
    return _apply(x, w, table, jnp.dtype(compute_dtype))


def _fwd(x, w, table, table_t, compute_dtype):
    return table_conv(x, w, table, table_t, compute_dtype), (x, w, table, table_t)


def _bwd(compute_dtype, res, dy):
    x, w, table, table_t = res
    dt = jnp.dtype(compute_dtype)
    dx = _apply(dy, jnp.swapaxes(w, 1, 2), table_t, dt).astype(x.dtype)
    n, k = table.shape
    # x made to depend on dy (0 x dy[0, 0], which XLA does not fold for floats): the dW gather then
    # cannot run in the forward, where the scheduler otherwise puts it (its inputs are ready
    # there), keeping every conv's (n, K x Cin) gathered rows alive until the backward
    xb = x + jnp.zeros((), x.dtype) * dy[0, 0].astype(x.dtype)
    g = _gather(xb, table, dt).reshape(n, k * x.shape[1])
    dw = jax.lax.dot_general(g, dy.astype(dt), (((0,), (0,)), ((), ())), preferred_element_type=_acc(dt))
    return dx, dw.reshape(w.shape).astype(w.dtype), None, None


table_conv.defvjp(_fwd, _bwd)


def mirror(table):
    """The transpose of a 3x3x3 submanifold table: offsets k and 26 - k are opposite."""
    return table[:, ::-1]
