"""Sparse-conv speed, this project against a plain PyTorch gather-matmul-scatter, in one run.

    python experiments/bench_sparse_conv.py [--reps 10] [--no-minkunet]

Measures (medians over --reps, taken in rounds that alternate torch and JAX, see main()):
- a submanifold 3x3x3 conv, 64 -> 64 channels, on a surface-like grid of ~30k voxels
  (~9 of 27 neighbours), forward and forward+backward: this project's default conv (on CPU the
  native gather-GEMM-scatter kernels, sparse/native.py), its pure-XLA blocked loop (what runs
  without a C++ compiler and on GPU), and torch (index_select / mm / in-place index_add_ per
  offset over the same kernel map);
- the same conv as three whole-array XLA ops (the straightforward JAX formulation);
- a dense matmul's GFLOP/s and the conv's useful GFLOP/s (2 * pairs * Cin * Cout / time);
- one block's (block x 64) @ (64 x 64) product in a loop, XLA against torch: the rate that
  bounds the blocked conv's forward and dx passes;
- host kernel-map building time for that grid (numpy, done in the loader thread), and its
  neighbour table built by the host and by the jitted program (model.maps="device");
- MinkUNet-34 forward+backward on a nuScenes-sized embedded scan (~30k points), default conv
  and pure-XLA conv;
- jit compilations over 20 scans of different sizes, against the number of capacity classes used
  (a voxel bucket and a point tier, sparse/batch.py: every static shape derives from the pair).
Then the same conv pinned to one core with one thread on each side (a child process under
`taskset -c 0`, torch.set_num_threads(1), XLA's Eigen pool off): the ratio on an idle machine
with both cores against the ratio when each framework gets one core, side by side
(--no-pinned skips it; --one-thread is the child's mode).
Last line: one JSON object. torch is optional (`pip install torch==2.13.0`); without it the torch
fields are null.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from largead_jax.common.timing import median_ms
from largead_jax.data import load_source
from largead_jax.models.minkunet import MinkUNet
from largead_jax.sparse.batch import build_batch
from largead_jax.sparse import native
from largead_jax.sparse.device_maps import submanifold_table
from largead_jax.sparse.kernel_map import CENTRE, blocks_from_pairs, neighbour_table, submanifold_pairs
from largead_jax.sparse.ops import sparse_conv, sparse_conv_reference

C = 64


def surface_grid(n=175):
    """A wavy height field, one voxel thick: ~30k voxels, ~9 neighbours each (a LiDAR surface)."""
    xx, yy = np.meshgrid(np.arange(n), np.arange(n))
    z = np.round(8 + 4 * np.sin(xx / 9.0) * np.cos(yy / 13.0)).astype(np.int64)
    return np.stack([np.zeros(n * n, np.int64), xx.ravel(), yy.ravel(), z.ravel()], 1)


def jax_timer(f, *args):
    def run():
        jax.block_until_ready(f(*args))
    return run


def torch_conv_fns(i, o, k, V):
    import torch

    torch.manual_seed(0)
    maps = [(torch.from_numpy(i[k == q].copy()), torch.from_numpy(o[k == q].copy())) for q in range(27)]
    x = torch.randn(V, C, requires_grad=True)
    W = (torch.randn(27, C, C) * 0.05).requires_grad_()

    def conv(x, W):
        out = torch.zeros(V, C)
        for q, (ii, oo) in enumerate(maps):
            if len(ii):  # in place: an out-of-place index_add would copy the output per offset
                out.index_add_(0, oo, x.index_select(0, ii) @ W[q])
        return out

    def fwd():
        with torch.no_grad():
            conv(x, W)

    def fwd_bwd():
        x.grad = W.grad = None
        (conv(x, W) ** 2).sum().backward()

    if os.environ.get("LARGEAD_BENCH_ONE_THREAD"):
        torch.set_num_threads(1)
    return fwd, fwd_bwd, torch.get_num_threads()


def torch_dense_matmul(rows):
    import torch

    a, b = torch.randn(rows, 1024), torch.randn(1024, 1024)

    def run():
        with torch.no_grad():
            a @ b

    return run


def torch_block_matmul(nblk, block):
    import torch

    a = torch.randn(nblk, block, C)
    w = torch.randn(27, C, C)

    def run():
        with torch.no_grad():
            for j in range(nblk):
                a[j] @ w[j % 27]

    return run


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--reps", type=int, default=10)
    p.add_argument("--no-minkunet", action="store_true")
    p.add_argument("--max-block", type=int, default=2048)
    p.add_argument("--no-pinned", action="store_true", help="skip the one-core, one-thread child run")
    p.add_argument("--one-thread", action="store_true", help=argparse.SUPPRESS)  # the child's mode
    a = p.parse_args()
    res = {"device": str(jax.devices()[0]), "backend": jax.default_backend(),
           "cores": len(os.sched_getaffinity(0))}

    coords = surface_grid()
    V = len(coords)
    t0 = time.perf_counter()
    i, o, k = submanifold_pairs(coords)
    nc = k != CENTRE  # the project's conv does the centre offset densely; torch does all 27
    km = blocks_from_pairs(i[nc], o[nc], k[nc], 27, a.max_block, V, V)
    res["host_kernel_map_ms"] = (time.perf_counter() - t0) * 1e3
    pairs = len(i)
    res.update(voxels=V, pairs=pairs, neighbours_per_voxel=pairs / V, block=a.max_block, blocks=km.num_blocks)
    # the same grid's neighbour table built by the jitted program (model.maps="device"), on this CPU
    c32, vmask = jnp.asarray(coords, jnp.int32), jnp.ones(V, bool)
    dev_table = jax.jit(submanifold_table)
    jax.block_until_ready(dev_table(c32, vmask))
    res["device_table_ms"] = median_ms(lambda: jax.block_until_ready(dev_table(c32, vmask)), max(3, a.reps // 3))
    res["host_table_ms"] = median_ms(lambda: neighbour_table(*submanifold_pairs(coords), 27, V, V), max(3, a.reps // 3))
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(V, C)).astype(np.float32))
    W = jnp.asarray(rng.normal(size=(27, C, C)).astype(np.float32) * 0.05)
    mi, mo, mk = (jnp.asarray(v) for v in (km.in_idx, km.out_idx, km.offset))
    full = blocks_from_pairs(i, o, k, 27, a.max_block, V, V)
    fi, fo, fk = (jnp.asarray(v) for v in (full.in_idx, full.out_idx, full.offset))
    valid = jnp.ones(V, bool)
    impl = "native" if native.use_native(jnp.float32) else "xla"
    res["impl"] = impl

    def conv_fns(impl):
        def conv(x, W):
            return sparse_conv(x, W, mi, mo, mk, V, centre_mask=valid, impl=impl)
        return jax.jit(conv), jax.jit(jax.grad(lambda x, W: (conv(x, W) ** 2).sum(), argnums=(0, 1)))

    fwd, fb = conv_fns(impl)
    xla_fwd, xla_fb = conv_fns("xla")
    np.testing.assert_allclose(fwd(x, W), xla_fwd(x, W), rtol=1e-3, atol=1e-3)
    ref_fwd = jax.jit(lambda x, W: sparse_conv_reference(x, W, fi, fo, fk, V))
    ref_fb = jax.jit(jax.grad(lambda x, W: (sparse_conv_reference(x, W, fi, fo, fk, V) ** 2).sum(), argnums=(0, 1)))
    np.testing.assert_allclose(fwd(x, W), ref_fwd(x, W), rtol=1e-3, atol=1e-3)
    A = jnp.asarray(rng.normal(size=(V, 1024)).astype(np.float32))
    B = jnp.asarray(rng.normal(size=(1024, 1024)).astype(np.float32))
    dense = jax.jit(lambda A, B: A @ B)

    # the conv's per-block product in both frameworks: what bounds the forward and the dW pass
    nblk = km.num_blocks
    Ab = jnp.asarray(rng.normal(size=(nblk, a.max_block, C)).astype(np.float32))
    blk_mm = jax.jit(lambda Ab, W: jax.lax.fori_loop(0, nblk, lambda j, c: c + (Ab[j] @ W[j % 27])[0], jnp.zeros(C)))

    try:
        t_fwd, t_fb, threads = torch_conv_fns(i, o, k, V)
        t_mm = torch_block_matmul(nblk, a.max_block)
        t_dense = torch_dense_matmul(V)
    except ImportError:
        t_fwd = t_fb = t_mm = t_dense = None
        threads = None
    # Rounds of a few reps per measurement, each after a pause: torch's OpenMP threads spin for a
    # while after their last parallel region and would steal the core from whatever runs next
    # (rep-by-rep interleaving slowed JAX by a fifth); rounds still spread machine noise over both.
    runs = {"jax_fwd": jax_timer(fwd, x, W), "jax_fb": jax_timer(fb, x, W), "xla_fwd": jax_timer(xla_fwd, x, W),
            "xla_fb": jax_timer(xla_fb, x, W), "xla3_fwd": jax_timer(ref_fwd, x, W),
            "xla3_fb": jax_timer(ref_fb, x, W), "dense": jax_timer(dense, A, B), "blk_mm": jax_timer(blk_mm, Ab, W)}
    if t_fwd is not None:
        runs.update(torch_fwd=t_fwd, torch_fb=t_fb, torch_blk_mm=t_mm, torch_dense=t_dense)
    times = {n: [] for n in runs}
    rounds = max(1, min(4, a.reps // 3))
    for rnd in range(rounds):
        for n, r in runs.items():
            time.sleep(0.5)
            r()
            for _ in range(-(-a.reps // rounds)):
                t = time.perf_counter()
                r()
                times[n].append(time.perf_counter() - t)
    med = {n: float(np.median(v)) * 1e3 if v else None for n, v in times.items()}
    flops = 2 * pairs * C * C
    dense_gflops = 2 * V * 1024 * 1024 / (med["dense"] / 1e3) / 1e9
    conv_gflops = flops / (med["jax_fwd"] / 1e3) / 1e9
    # torch's (MKL / oneDNN) dense rate as well: a stricter yardstick than XLA's own
    torch_dense = 2 * V * 1024 * 1024 / (med.get("torch_dense") / 1e3) / 1e9 if med.get("torch_dense") else None
    res.update(torch_dense_matmul_gflops=torch_dense,
               roofline_fraction_fwd_torch_dense=conv_gflops / torch_dense if torch_dense else None)
    res.update(jax_fwd_ms=med["jax_fwd"], jax_fwd_bwd_ms=med["jax_fb"], xla_blocked_fwd_ms=med["xla_fwd"],
               xla_blocked_fwd_bwd_ms=med["xla_fb"], xla_whole_array_fwd_ms=med["xla3_fwd"],
               xla_whole_array_fwd_bwd_ms=med["xla3_fb"], torch_fwd_ms=med.get("torch_fwd"),
               torch_fwd_bwd_ms=med.get("torch_fb"), torch_threads=threads, dense_matmul_gflops=dense_gflops,
               conv_fwd_useful_gflops=conv_gflops, roofline_fraction_fwd=conv_gflops / dense_gflops)
    blk_flops = 2 * nblk * a.max_block * C * C
    res["block_matmul_gflops"] = blk_flops / (med["blk_mm"] / 1e3) / 1e9
    t_blk = med.get("torch_blk_mm")
    res["torch_block_matmul_gflops"] = blk_flops / (t_blk / 1e3) / 1e9 if t_blk else None
    res["speedup_vs_torch_fwd"] = med.get("torch_fwd") / med["jax_fwd"] if med.get("torch_fwd") else None
    res["speedup_vs_torch_fwd_bwd"] = med.get("torch_fb") / med["jax_fb"] if med.get("torch_fb") else None
    res["xla_blocked_speedup_vs_torch_fwd_bwd"] = med.get("torch_fb") / med["xla_fb"] if med.get("torch_fb") else None

    print(f"submanifold 3x3x3 conv {C}->{C}, {V} voxels, {pairs} pairs ({pairs / V:.1f}/voxel), "
          f"host map build {res['host_kernel_map_ms']:.0f} ms; neighbour table: host {res['host_table_ms']:.0f} ms, "
          f"jitted on this {res['backend']} (model.maps='device') {res['device_table_ms']:.0f} ms")
    print(f"{'':<34}{'forward ms':>12}{'fwd+bwd ms':>12}")
    print(f"{'torch gather-mm-scatter':<34}{_f(med.get('torch_fwd')):>12}{_f(med.get('torch_fb')):>12}")
    print(f"{'jax, whole-array XLA ops':<34}{_f(med['xla3_fwd']):>12}{_f(med['xla3_fb']):>12}")
    print(f"{'jax, blocked fori_loop (xla)':<34}{_f(med['xla_fwd']):>12}{_f(med['xla_fb']):>12}")
    print(f"{'jax, this project (' + impl + ')':<34}{_f(med['jax_fwd']):>12}{_f(med['jax_fb']):>12}")
    td = "n/a" if torch_dense is None else f"{torch_dense:.1f}"
    print(f"dense matmul ({V}x1024 @ 1024x1024) XLA {dense_gflops:.1f} GFLOP/s, torch {td} GFLOP/s; conv forward "
          f"{conv_gflops:.1f} useful GFLOP/s = {100 * res['roofline_fraction_fwd']:.0f}% of XLA's"
          + ("" if torch_dense is None else f", {100 * res['roofline_fraction_fwd_torch_dense']:.0f}% of torch's"))
    tb = res["torch_block_matmul_gflops"]
    print(f"one block's product ({a.max_block}x{C} @ {C}x{C}, {nblk} in a loop): XLA {res['block_matmul_gflops']:.0f} "
          f"GFLOP/s, torch {'n/a' if tb is None else f'{tb:.0f}'} GFLOP/s")

    if not a.no_minkunet and not a.one_thread:
        res.update(minkunet_and_compilations(a.reps, a.max_block, impl))
    if not a.no_pinned and not a.one_thread:
        res["pinned_one_thread"] = pinned = one_thread_run(a.reps, a.max_block)
        if pinned is not None:
            print(f"\n{'speed-up over torch':<34}{'2 threads':>12}{'1 core, 1 thread':>18}")
            for key, label in (("speedup_vs_torch_fwd", "forward"), ("speedup_vs_torch_fwd_bwd", "forward+backward")):
                print(f"{label:<34}{_x(res.get(key)):>12}{_x(pinned.get(key)):>18}")
    print(json.dumps(res))


def one_thread_run(reps, max_block) -> dict | None:
    """This benchmark's conv part in a child pinned to core 0 with one thread per framework; its
    JSON result, or None where taskset is missing."""
    if shutil.which("taskset") is None:
        print("taskset not found: the pinned one-thread run is skipped")
        return None
    env = dict(os.environ, LARGEAD_BENCH_ONE_THREAD="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip())
    out = subprocess.run(["taskset", "-c", "0", sys.executable, __file__, "--one-thread", "--no-minkunet",
                          "--reps", str(reps), "--max-block", str(max_block)],
                         env=env, check=True, capture_output=True, text=True).stdout
    res = json.loads(out.strip().splitlines()[-1])
    if res["cores"] != 1 or (res["torch_threads"] not in (None, 1)):
        raise RuntimeError(f"the pinned child saw {res['cores']} cores and {res['torch_threads']} torch threads")
    return res


def _x(v):
    return "n/a" if v is None else f"{v:.2f}x"


def _f(v):
    return "n/a" if v is None else f"{v:.1f}"


def minkunet_and_compilations(reps, max_block, impl):
    out = {}
    src = load_source("synthetic:nuscenes_like", num_scenes=4, frames_per_scene=5, cameras=False)
    frame = src[0]
    model = MinkUNet("minkunet34", 1.0)

    def inputs(points, feats):
        sb = build_batch([points], max_block=max_block)
        f = np.zeros((sb.capacity.points, feats.shape[1]), np.float32)
        f[: len(feats)] = feats
        return sb, jnp.asarray(f), jax.tree_util.tree_map(jnp.asarray, sb.arrays())

    sb, f, b = inputs(frame.points, frame.features / np.array([255.0, 31.0], np.float32))
    variables = jax.jit(lambda f, b: model.init(jax.random.key(0), f, b, train=True))(f, b)

    def time_step(name):
        def loss(params, stats, f, b):
            y, upd = model.apply({"params": params, "batch_stats": stats}, f, b, train=True, mutable=["batch_stats"])
            return (y ** 2).mean(), upd

        step = jax.jit(jax.value_and_grad(loss, has_aux=True))
        t = time.perf_counter()
        compiled = step.lower(variables["params"], variables["batch_stats"], f, b).compile()
        out[f"{name}_compile_s"] = time.perf_counter() - t
        run = jax_timer(compiled, variables["params"], variables["batch_stats"], f, b)
        out[f"{name}_fwd_bwd_ms"] = median_ms(run, max(3, reps // 3))

    time_step("minkunet34")
    out["minkunet34_points"] = frame.num_points
    out["minkunet34_voxels"] = sb.num_voxels
    print(f"MinkUNet-34 (full width) forward+backward on {frame.num_points} points, {impl} conv: "
          f"{out['minkunet34_fwd_bwd_ms']:.0f} ms (compile {out['minkunet34_compile_s']:.1f} s)")
    if impl != "xla":  # the same step with the pure-XLA conv, side by side
        before = os.environ.get("LARGEAD_SPARSE_KERNEL")
        os.environ["LARGEAD_SPARSE_KERNEL"] = "xla"  # read when the step is traced
        try:
            time_step("minkunet34_xla")
        finally:
            if before is None:
                os.environ.pop("LARGEAD_SPARSE_KERNEL")
            else:
                os.environ["LARGEAD_SPARSE_KERNEL"] = before
        print(f"MinkUNet-34 (full width) forward+backward, same scan, xla conv: "
              f"{out['minkunet34_xla_fwd_bwd_ms']:.0f} ms (compile {out['minkunet34_xla_compile_s']:.1f} s)")

    # compilations over 20 scans of different sizes: random crops of the sequence's scans
    small = MinkUNet("minkunet18", 0.25)
    v_small = None
    fwd = jax.jit(lambda v, f, b: small.apply(v, f, b, train=False))
    rng = np.random.default_rng(0)
    buckets = set()
    sizes = []
    for s in range(20):
        fr = src[s]
        keep = rng.random(fr.num_points) < rng.uniform(0.2, 1.0)
        sb, f, b = inputs(fr.points[keep], fr.features[keep] / np.array([255.0, 31.0], np.float32))
        if v_small is None:
            v_small = jax.jit(lambda f, b: small.init(jax.random.key(0), f, b, train=True))(f, b)
        jax.block_until_ready(fwd(v_small, f, b))
        buckets.add((sb.capacity.bucket, sb.capacity.points))  # a capacity class: voxel bucket x point tier
        sizes.append(int(keep.sum()))
    out["compilations"] = int(fwd._cache_size())
    out["buckets"] = len(buckets)
    out["scan_sizes"] = [min(sizes), max(sizes)]
    out["voxel_buckets"] = len({b for b, _ in buckets})
    print(f"20 scans of {min(sizes)}..{max(sizes)} points: {out['compilations']} compilations, "
          f"{out['buckets']} capacity classes used ({out['voxel_buckets']} voxel buckets x point tiers)")
    return out


if __name__ == "__main__":
    main()
