"""The sparse conv's formulations on one accelerator, beside torch's gather-mm-scatter and spconv.

    python experiments/bench_gpu.py [--out bench_gpu.json] [--reps 10]   # on the GPU machine (< 6 min on an H100)
    python experiments/bench_gpu.py --dry-run                             # on a CPU, tiny sizes (CI runs this)

On the embedded 4- and 8-scan nuScenes-like batches (the default buckets): single convs (the
level-0 3x3x3 conv at 32 -> 32 channels and the deepest level's at 256 -> 256) and MinkUNet-34
(width 1.0) forward + backward, for every formulation:
- "loop": the blocked fori_loop over the kernel map (sparse/ops.py; its trip count is a runtime
  value, so the GPU runtime syncs with the host every iteration);
- "loop_cmdbuf": the same with XLA's command buffers for WHILE / CONDITIONAL, in its own process
  (XLA_FLAGS are read at start-up);
- "table" and "table_bf16": the neighbour table, one gather and one matmul (sparse/table.py);
- "pallas": the Pallas kernel (sparse/pallas_conv.py; Triton on a GPU);
- "torch": index_select / mm / index_add_ per offset over the same map, on the same device;
- "spconv": spconv 2.x SubMConv3d on the same voxels, where it imports (it is not on the GPU
  image: carry it as wheels, e.g. spconv-cu126 2.3.8 + cumm-cu126 0.7.11 + pccm, ccimport, fire,
  termcolor, lark downloaded with `pip download --no-deps` into a carried folder, then
  `pip install --no-index --find-links <folder> spconv-cu126` on the machine).
Each case prints median ms over --reps runs after 2 warm-ups, useful TFLOP/s (2 x pairs x Cin x
Cout / time), compile seconds, peak device memory and the host's map-building ms; the JSON so
far is rewritten after every case (a timeout still leaves numbers); the last line is one JSON
object.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from largead_jax.common.timing import median_ms


def batches(scans_list, dry):
    """(n scans, SparseBatch, map-building ms) of the embedded nuScenes-like scans."""
    from largead_jax.data import load_source
    from largead_jax.sparse.batch import build_batch

    src = load_source("synthetic:nuscenes_like", num_scenes=2, frames_per_scene=4, cameras=False)
    out = []
    for n in scans_list:
        pts = [src[i % len(src)].points[: 3000 if dry else None] for i in range(n)]
        t = time.perf_counter()
        sb = build_batch(pts)
        out.append((n, sb, 1e3 * (time.perf_counter() - t)))
    return out


def _peak_bytes():
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def jax_cases(sb, impls, reps, dry, arch_width):
    import jax
    import jax.numpy as jnp

    from largead_jax.models.minkunet import MinkUNet
    from largead_jax.sparse.ops import conv

    sp = jax.tree_util.tree_map(jnp.asarray, sb.arrays())
    levels = [0, len(sb.sub) - 1]
    chans = [32, 64 if dry else 256]
    rng = np.random.default_rng(0)
    out = {}
    for impl in impls:
        name, dtype = ("table", "bfloat16") if impl == "table_bf16" else (impl, "float32")
        for lvl, c in zip(levels, chans):
            m, n = sp.sub[lvl], sp.voxel_mask[lvl].shape[0]
            x = jnp.asarray(rng.normal(size=(n, c)).astype(np.float32))
            w = jnp.asarray(rng.normal(size=(27, c, c)).astype(np.float32) * 0.05)
            mask = sp.voxel_mask[lvl]

            def loss(x, w, m=m, n=n, mask=mask):
                return (conv(x, w, m, n, centre_mask=mask, impl=name, compute_dtype=dtype) ** 2).sum()

            f = jax.jit(jax.grad(loss, argnums=(0, 1)))
            t = time.perf_counter()
            jax.block_until_ready(f(x, w))
            compile_s = time.perf_counter() - t
            fwd = jax.jit(lambda x, w, m=m, n=n, mask=mask: conv(x, w, m, n, centre_mask=mask, impl=name,
                                                                 compute_dtype=dtype))
            ms_f = median_ms(lambda: jax.block_until_ready(fwd(x, w)), reps, warmup=2)
            ms_fb = median_ms(lambda: jax.block_until_ready(f(x, w)), reps, warmup=2)
            pairs = int(sb.sub[lvl].pairs) + int(sb.num_voxels[lvl])  # the centre offset's pairs too
            out[f"conv_l{lvl}_{c}_{impl}"] = dict(fwd_ms=ms_f, fwd_bwd_ms=ms_fb, compile_s=compile_s,
                                                  fwd_tflops=2 * pairs * c * c / (ms_f * 1e-3) / 1e12, pairs=pairs,
                                                  peak_bytes=_peak_bytes())
        arch, width = arch_width
        model = MinkUNet(arch, width, compute_dtype=dtype)
        x = jnp.ones((sb.capacity.points, 2))
        impl_env = os.environ.get("LARGEAD_SPARSE_KERNEL")
        os.environ["LARGEAD_SPARSE_KERNEL"] = name
        try:
            v = model.init(jax.random.key(0), x, sp, train=True)

            def step(p):
                y, _ = model.apply({"params": p, "batch_stats": v["batch_stats"]}, x, sp, train=True,
                                   mutable=["batch_stats"])
                return (y ** 2).mean()

            g = jax.jit(jax.value_and_grad(step))
            t = time.perf_counter()
            jax.block_until_ready(g(v["params"]))
            compile_s = time.perf_counter() - t
            ms_fb = median_ms(lambda: jax.block_until_ready(g(v["params"])), reps, warmup=2)
            out[f"{arch}_{impl}"] = dict(fwd_bwd_ms=ms_fb, compile_s=compile_s, peak_bytes=_peak_bytes())
        finally:
            if impl_env is None:
                os.environ.pop("LARGEAD_SPARSE_KERNEL", None)
            else:
                os.environ["LARGEAD_SPARSE_KERNEL"] = impl_env
    return out


def torch_cases(sb, reps, dry):
    """torch gather-mm-scatter over the same map (and spconv where it imports), fwd and fwd+bwd."""
    try:
        import torch
    except ImportError:
        return {"torch": None}
    dev = "cuda" if torch.cuda.is_available() else "cpu"
    out = {}
    rng = np.random.default_rng(0)
    for lvl, c in ((0, 32), (len(sb.sub) - 1, 64 if dry else 256)):
        km, n = sb.sub[lvl], sb.voxel_mask[lvl].shape[0]
        real = km.offset >= 0
        ii = torch.as_tensor(km.in_idx[real].ravel().astype(np.int64), device=dev)
        oo = torch.as_tensor(km.out_idx[real].ravel().astype(np.int64), device=dev)
        kk = np.repeat(km.offset[real], km.in_idx.shape[1])
        groups = [(ii[torch.as_tensor(np.flatnonzero(kk == k), device=dev)],
                   oo[torch.as_tensor(np.flatnonzero(kk == k), device=dev)], k) for k in np.unique(kk)]
        xs = rng.normal(size=(n + 1, c)).astype(np.float32)
        xs[n] = 0  # the zero row padding pairs read
        x = torch.tensor(xs, device=dev, requires_grad=True)
        w = torch.tensor(rng.normal(size=(27, c, c)).astype(np.float32) * 0.05, device=dev, requires_grad=True)

        def fwd():
            y = torch.cat([x[:n] @ w[13], torch.zeros(1, c, device=dev)])  # row n: padding pairs' dump row
            for i, o, k in groups:
                y = y.index_add(0, o, x[i] @ w[k])
            return y[:n]

        def sync():
            if dev == "cuda":
                torch.cuda.synchronize()

        def run_f():
            with torch.no_grad():
                fwd()
            sync()

        def run_fb():
            fwd().pow(2).sum().backward()
            sync()

        if dev == "cuda":
            torch.cuda.reset_peak_memory_stats()
        pairs = int(km.pairs) + int(sb.num_voxels[lvl])
        ms_f = median_ms(run_f, reps, warmup=2)
        out[f"conv_l{lvl}_{c}_torch"] = dict(fwd_ms=ms_f, fwd_bwd_ms=median_ms(run_fb, reps, warmup=2),
                                             fwd_tflops=2 * pairs * c * c / (ms_f * 1e-3) / 1e12, device=dev,
                                             peak_bytes=torch.cuda.max_memory_allocated() if dev == "cuda" else None)
        out.update(spconv_case(sb, lvl, c, reps))
    return out


def spconv_case(sb, lvl, c, reps):
    try:
        import spconv.pytorch as spc
        import torch
    except ImportError:
        return {f"conv_l{lvl}_{c}_spconv": None}
    coords = sb.coords[lvl][: sb.num_voxels[lvl]]
    idx = torch.as_tensor(coords, dtype=torch.int32, device="cuda")
    feats = torch.randn(len(coords), c, device="cuda")
    shape = (coords[:, 1:].max(0) + 1).tolist()
    layer = spc.SubMConv3d(c, c, 3, indice_key="subm").cuda()
    x = spc.SparseConvTensor(feats, idx, shape, int(coords[:, 0].max()) + 1)

    def run():
        layer(x)
        torch.cuda.synchronize()

    return {f"conv_l{lvl}_{c}_spconv": dict(fwd_ms=median_ms(run, reps, warmup=2))}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--out", default=os.path.join(os.environ.get("OUT", "."), "bench_gpu.json"))
    p.add_argument("--reps", type=int, default=10)
    p.add_argument("--dry-run", action="store_true", help="CPU, tiny sizes: checks the script runs")
    p.add_argument("--impls", default="loop,table,table_bf16,pallas")
    p.add_argument("--child", default="", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.dry_run:
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax

    scans = [1] if a.dry_run else [4, 8]
    reps = 1 if a.dry_run else a.reps
    arch = ("minkunet18", 0.25) if a.dry_run else ("minkunet34", 1.0)
    impl_names = {"loop": "xla"}
    res = {"device": str(jax.devices()[0]), "jax": jax.__version__, "dry_run": a.dry_run, "cases": {}}
    out = Path(a.out)

    def save():
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=1))

    for n, sb, map_ms in batches(scans, a.dry_run):
        key = f"{n}scans"
        res["cases"][key] = {"voxels": sb.num_voxels, "map_build_ms": map_ms}
        impls = a.child.split(",") if a.child else a.impls.split(",")
        for impl in impls:
            r = jax_cases(sb, [impl_names.get(impl, impl)], reps, a.dry_run, arch)
            res["cases"][key].update({k.replace(f"_{impl_names.get(impl, impl)}", f"_{impl}"): v for k, v in r.items()})
            save()
            print(key, impl, {k: round(v.get("fwd_bwd_ms") or 0, 2) for k, v in r.items() if v}, flush=True)
        if a.child:
            continue
        res["cases"][key].update(torch_cases(sb, reps, a.dry_run))
        save()
    if not a.child and not a.dry_run:  # the loop with command buffers, in a process of its own
        env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "")
                   + " --xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL")
        sub = out.with_name(out.stem + "_cmdbuf.json")
        r = subprocess.run([sys.executable, __file__, "--child", "loop", "--out", str(sub), "--reps", str(reps)],
                           env=env, capture_output=True, text=True)
        if sub.exists():
            for key, cases in json.loads(sub.read_text())["cases"].items():
                res["cases"][key].update({k.replace("_loop", "_loop_cmdbuf"): v for k, v in cases.items()
                                          if k.endswith("_loop")})
        else:
            res["loop_cmdbuf_error"] = r.stderr[-2000:]
        save()
    print(json.dumps(res))


if __name__ == "__main__":
    main()
