"""The sparse conv's formulations on one accelerator, beside torch's gather-mm-scatter and spconv.

    PYTHONPATH=$PWD python experiments/bench_gpu.py --out $OUT/bench_gpu.json   # the GPU machine
    python experiments/bench_gpu.py --dry-run --out /tmp/b.json                  # a CPU, tiny sizes

On the GPU machine (its own jax, no network, no project install) the repository on PYTHONPATH
is enough (the script adds its root itself): it needs jax, flax, numpy; torch and spconv are
optional (spconv is not on that image: carry its wheels, e.g. spconv-cu126 2.3.8 + cumm-cu126
0.7.11 + pccm, ccimport, fire, termcolor, lark, fetched with `pip download --no-deps` into a
carried folder, then `pip install --no-index --find-links <folder> spconv-cu126`).

The cases, cheapest first, on the embedded nuScenes-like 4-scan batch (then the 8-scan one):
- single convs (level 0 at 32 -> 32 channels, the deepest level at 256 -> 256), forward and
  forward + backward, for each formulation: "table" (fp32 at matmul precision "highest", the
  project's default: JAX's GPU default would be TF32), "table_bf16", "pallas" and
  "pallas_bf16" (the implicit-GEMM Triton kernels, sparse/pallas_conv.py), "loop" (the blocked
  fori_loop, sparse/ops.py);
- the fair pairs beside them: torch gather-mm-scatter and spconv SubMConv3d in fp32 (against
  table / pallas fp32) and fp16 (against table_bf16 / pallas_bf16), forward and forward + backward;
- MinkUNet-34 (width 1.0) forward and forward + backward with the batch and the variables as
  arguments of the jitted program (the training step's shape: no constants), one compile per
  formulation, on the 4-scan batch only;
- "loop_cmdbuf": the loop with XLA's command buffers for WHILE / CONDITIONAL, in a child
  process (XLA_FLAGS are read at start-up), with the budget left.
Each case is guarded: an error is recorded as {"error": ...} and the next case runs. A case
that cannot finish in the time left (--budget-s, default 330 s: one 6-minute device call with
room to copy the results) is recorded as skipped. Every case appends its JSON line to
OUT.jsonl as it finishes and rewrites OUT (the whole result so far), so a killed run keeps
every finished number. Per case: median ms over --reps after 2 warm-ups, compile seconds, the
compiled program's memory (arguments, outputs, temporaries: XLA's memory analysis) and the
device's peak bytes so far; convs also useful TFLOP/s (2 x pairs x Cin x Cout / time). Per
batch: the host's ms building every map and building the coordinates only, and the case
"device_maps": the jitted program building the tables from those coordinates on the device. Last line: the result as one JSON object.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # the repository, without an install
from largead_jax.common.timing import median_ms  # noqa: E402

IMPLS = {"table": ("table", "float32"), "table_bf16": ("table", "bfloat16"), "pallas": ("pallas", "float32"),
         "pallas_bf16": ("pallas", "bfloat16"), "loop": ("xla", "float32")}
RESERVE_S = {"conv": 20, "torch": 15, "minkunet": 150, "child": 120}   # what a case may need, compile included


def batches(scans_list, dry):
    """(n scans, SparseBatch, {host ms building every map, host ms of the coordinates only
    (model.maps="device")}) of the embedded nuScenes-like scans."""
    from largead_jax.data import load_source
    from largead_jax.sparse.batch import build_batch

    src = load_source("synthetic:nuscenes_like", num_scenes=2, frames_per_scene=4, cameras=False)
    out = []
    for n in scans_list:
        pts = [src[i % len(src)].points[: 3000 if dry else None] for i in range(n)]
        t = time.perf_counter()
        sb = build_batch(pts)
        t1 = time.perf_counter()
        build_batch(pts, maps="device")
        out.append((n, sb, {"map_build_ms": 1e3 * (t1 - t), "coords_build_ms": 1e3 * (time.perf_counter() - t1)}))
    return out


def device_maps_case(sb, reps):
    """The jitted program's own map building (model.maps="device") on the accelerator."""
    import jax
    import jax.numpy as jnp

    from largead_jax.sparse.device_maps import with_device_maps

    sp = jax.tree_util.tree_map(jnp.asarray, dataclasses.replace(sb, maps="device").arrays())
    f, s, mem = _compiled(jax.jit(with_device_maps), sp)
    return dict(build_ms=median_ms(lambda: jax.block_until_ready(f(sp)), reps, warmup=2), compile_s=s,
                compiled_bytes=mem, peak_bytes=_peak_bytes())


def _peak_bytes():
    import jax

    return (jax.devices()[0].memory_stats() or {}).get("peak_bytes_in_use")


def _compiled(f, *args):
    """(compiled program, compile seconds, its memory analysis as a dict)."""
    t = time.perf_counter()
    c = f.lower(*args).compile()
    s = time.perf_counter() - t
    ma = c.memory_analysis()
    mem = None if ma is None else {k: int(getattr(ma, f"{k}_size_in_bytes")) for k in ("argument", "output", "temp")}
    return c, s, mem


def _precision(dtype):
    import jax

    return jax.default_matmul_precision("highest" if dtype == "float32" else "default")


def conv_levels(sb, dry):
    """(level, channels) of the two single-conv cases."""
    return [(0, 32), (len(sb.sub) - 1, 64 if dry else 256)]


def conv_case(sb, lvl, c, impl, reps):
    import jax
    import jax.numpy as jnp

    from largead_jax.sparse.ops import conv

    name, dtype = IMPLS[impl]
    sp = jax.tree_util.tree_map(jnp.asarray, sb.arrays())
    m, mask, n = sp.sub[lvl], sp.voxel_mask[lvl], int(sp.voxel_mask[lvl].shape[0])
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(n, c)).astype(np.float32))
    w = jnp.asarray(rng.normal(size=(27, c, c)).astype(np.float32) * 0.05)

    def fwd(x, w, m, mask):
        return conv(x, w, m, n, centre_mask=mask, impl=name, compute_dtype=dtype)

    with _precision(dtype):
        f, f_s, f_mem = _compiled(jax.jit(fwd), x, w, m, mask)
        g, g_s, g_mem = _compiled(jax.jit(jax.grad(lambda *a: (fwd(*a) ** 2).sum(), argnums=(0, 1))), x, w, m, mask)
    ms_f = median_ms(lambda: jax.block_until_ready(f(x, w, m, mask)), reps, warmup=2)
    ms_fb = median_ms(lambda: jax.block_until_ready(g(x, w, m, mask)), reps, warmup=2)
    pairs = int(sb.sub[lvl].pairs) + int(sb.num_voxels[lvl])  # the centre offset's pairs too
    return dict(fwd_ms=ms_f, fwd_bwd_ms=ms_fb, compile_s=f_s + g_s, fwd_tflops=2 * pairs * c * c / (ms_f * 1e-3) / 1e12,
                pairs=pairs, compiled_fwd_bytes=f_mem, compiled_fwd_bwd_bytes=g_mem, peak_bytes=_peak_bytes())


def minkunet_case(sb, impl, reps, arch_width):
    import jax
    import jax.numpy as jnp

    from largead_jax.models.minkunet import MinkUNet
    from largead_jax.sparse import native

    name, dtype = IMPLS[impl]
    arch, width = arch_width
    sp = jax.tree_util.tree_map(jnp.asarray, sb.arrays())
    model = MinkUNet(arch, width, compute_dtype=dtype)
    x = jnp.ones((sb.capacity.points, 2))

    def fwd(p, bs, x, sp):
        y, upd = model.apply({"params": p, "batch_stats": bs}, x, sp, train=True, mutable=["batch_stats"])
        return y, upd["batch_stats"]

    def loss(p, bs, x, sp):
        y, new_bs = fwd(p, bs, x, sp)
        return (y.astype(jnp.float32) ** 2).mean(), new_bs

    with native.configured(name), _precision(dtype):
        v = jax.jit(lambda k, x, sp: model.init(k, x, sp, train=True))(jax.random.key(0), x, sp)
        args = (v["params"], v["batch_stats"], x, sp)
        f, f_s, f_mem = _compiled(jax.jit(fwd), *args)
        g, g_s, g_mem = _compiled(jax.jit(jax.value_and_grad(loss, has_aux=True)), *args)
    return dict(fwd_ms=median_ms(lambda: jax.block_until_ready(f(*args)), reps, warmup=2),
                fwd_bwd_ms=median_ms(lambda: jax.block_until_ready(g(*args)), reps, warmup=2), compile_s=f_s + g_s,
                compiled_fwd_bytes=f_mem, compiled_fwd_bwd_bytes=g_mem, peak_bytes=_peak_bytes())


def torch_case(sb, lvl, c, reps, half: bool):
    """torch gather-mm-scatter over the project's map, on the GPU when there is one."""
    import torch

    dev = "cuda" if torch.cuda.is_available() else "cpu"
    dt = torch.float16 if half and dev == "cuda" else torch.float32
    km, n = sb.sub[lvl], sb.voxel_mask[lvl].shape[0]
    real = km.offset >= 0
    ii = torch.as_tensor(km.in_idx[real].ravel().astype(np.int64), device=dev)
    oo = torch.as_tensor(km.out_idx[real].ravel().astype(np.int64), device=dev)
    kk = np.repeat(km.offset[real], km.in_idx.shape[1])
    groups = [(ii[torch.as_tensor(np.flatnonzero(kk == k), device=dev)],
               oo[torch.as_tensor(np.flatnonzero(kk == k), device=dev)], int(k)) for k in np.unique(kk)]
    rng = np.random.default_rng(0)
    xs = rng.normal(size=(n + 1, c)).astype(np.float32)
    xs[n] = 0  # the zero row the padding pairs read
    x = torch.tensor(xs, device=dev, dtype=dt, requires_grad=True)
    w = torch.tensor(rng.normal(size=(27, c, c)).astype(np.float32) * 0.05, device=dev, dtype=dt, requires_grad=True)

    def fwd():
        y = torch.cat([x[:n] @ w[13], torch.zeros(1, c, device=dev, dtype=dt)])  # row n: the padding pairs' dump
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
        x.grad = w.grad = None
        fwd().float().pow(2).sum().backward()
        sync()

    if dev == "cuda":
        torch.cuda.reset_peak_memory_stats()
    pairs = int(km.pairs) + int(sb.num_voxels[lvl])
    ms_f = median_ms(run_f, reps, warmup=2)
    return dict(fwd_ms=ms_f, fwd_bwd_ms=median_ms(run_fb, reps, warmup=2), dtype=str(dt).split(".")[-1],
                fwd_tflops=2 * pairs * c * c / (ms_f * 1e-3) / 1e12, device=dev,
                peak_bytes=torch.cuda.max_memory_allocated() if dev == "cuda" else None)


def spconv_case(sb, lvl, c, reps, half: bool):
    """spconv 2.x SubMConv3d on the same voxels (a submanifold 3x3x3 conv: level 0's kind)."""
    import spconv.pytorch as spc
    import torch

    dt = torch.float16 if half else torch.float32
    coords = sb.coords[lvl][: sb.num_voxels[lvl]]
    idx = torch.as_tensor(coords, dtype=torch.int32, device="cuda")
    feats = torch.randn(len(coords), c, device="cuda", dtype=dt, requires_grad=True)
    shape = (coords[:, 1:].max(0) + 1).tolist()
    layer = spc.SubMConv3d(c, c, 3, indice_key="subm").cuda().to(dt)

    def run_f():
        with torch.no_grad():
            layer(spc.SparseConvTensor(feats, idx, shape, int(coords[:, 0].max()) + 1))
        torch.cuda.synchronize()

    def run_fb():
        feats.grad = None
        layer(spc.SparseConvTensor(feats, idx, shape, int(coords[:, 0].max()) + 1)).features.float().pow(2).sum() \
            .backward()
        torch.cuda.synchronize()

    torch.cuda.reset_peak_memory_stats()
    return dict(fwd_ms=median_ms(run_f, reps, warmup=2), fwd_bwd_ms=median_ms(run_fb, reps, warmup=2),
                dtype=str(dt).split(".")[-1], peak_bytes=torch.cuda.max_memory_allocated())


def _importable(name: str) -> bool:
    try:
        __import__(name)
        return True
    except ImportError:
        return False


def plan(data, impls, reps, dry, arch_width, with_minkunet=True):
    """[(case key, reserve kind, thunk)], cheapest first."""
    cases = []
    for n, sb, _ in data:
        key = f"{n}scans"
        cases.append((f"{key}/device_maps", "conv", lambda sb=sb: device_maps_case(sb, reps)))
        for lvl, c in conv_levels(sb, dry):
            for impl in impls:
                cases.append((f"{key}/conv_l{lvl}_{c}_{impl}", "conv",
                              lambda sb=sb, lvl=lvl, c=c, impl=impl: conv_case(sb, lvl, c, impl, reps)))
            for half in (False, True):
                tag = "fp16" if half else "fp32"
                if _importable("torch"):
                    cases.append((f"{key}/conv_l{lvl}_{c}_torch_{tag}", "torch",
                                  lambda sb=sb, lvl=lvl, c=c, half=half: torch_case(sb, lvl, c, reps, half)))
                if lvl == 0 and _importable("spconv"):
                    cases.append((f"{key}/conv_l{lvl}_{c}_spconv_{tag}", "torch",
                                  lambda sb=sb, lvl=lvl, c=c, half=half: spconv_case(sb, lvl, c, reps, half)))
        if with_minkunet and n == data[0][0]:   # the whole network on the first batch only: one compile each
            order = [i for i in impls if i != "loop"] + [i for i in impls if i == "loop"]   # the slow loop last
            for impl in order:
                cases.append((f"{key}/{arch_width[0]}_{impl}", "minkunet",
                              lambda sb=sb, impl=impl: minkunet_case(sb, impl, reps, arch_width)))
    return cases


def main(argv=None):
    p = argparse.ArgumentParser(description="sparse conv formulations on one accelerator")
    p.add_argument("--out", default=os.path.join(os.environ.get("OUT") or "/tmp", "bench_gpu.json"))
    p.add_argument("--reps", type=int, default=10)
    p.add_argument("--budget-s", type=float, default=330.0, help="start no case that cannot finish in the time left")
    p.add_argument("--dry-run", action="store_true", help="CPU, tiny sizes: checks the script runs")
    p.add_argument("--impls", default="table,table_bf16,pallas,pallas_bf16,loop")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)   # the command-buffer run
    a = p.parse_args(argv)
    if a.dry_run:
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax

    t_start = time.perf_counter()
    impls = a.impls.split(",")
    unknown = sorted(set(impls) - set(IMPLS))
    if unknown:
        raise SystemExit(f"error: --impls {unknown}: choose from {sorted(IMPLS)}")
    reps = 1 if a.dry_run else a.reps
    arch = ("minkunet18", 0.25) if a.dry_run else ("minkunet34", 1.0)
    out = Path(a.out)
    lines = out.with_suffix(".jsonl")
    res = {"device": str(jax.devices()[0]), "jax": jax.__version__, "dry_run": a.dry_run, "budget_s": a.budget_s,
           "cases": {}}

    def record(key, value):
        batch, case = key.split("/", 1)
        res["cases"].setdefault(batch, {})[case] = value
        out.parent.mkdir(parents=True, exist_ok=True)
        with lines.open("a") as fh:
            fh.write(json.dumps({"case": key, **({"result": value} if not isinstance(value, dict) else value)}) + "\n")
        out.write_text(json.dumps(res, indent=1))
        brief = {k: round(v, 3) for k, v in value.items() if k.endswith("_ms") and v} if isinstance(value, dict) else ""
        print(key, brief or value, flush=True)

    data = batches([1] if a.dry_run else [4, 8], a.dry_run)
    for n, sb, host_ms in data:
        res["cases"][f"{n}scans"] = {"voxels": [int(v) for v in sb.num_voxels], **host_ms}
    for key, kind, thunk in plan(data, impls, reps, a.dry_run, arch, with_minkunet=not a.child):
        left = a.budget_s - (time.perf_counter() - t_start)
        if left < RESERVE_S[kind] and not a.dry_run:
            record(key, {"skipped": f"time budget: {left:.0f} s left, a {kind} case reserves {RESERVE_S[kind]} s"})
            continue
        try:
            record(key, thunk())
        except Exception as e:  # noqa: BLE001 - one failing formulation must not stop the others
            record(key, {"error": f"{type(e).__name__}: {str(e)[:1500]}"})
    left = a.budget_s - (time.perf_counter() - t_start)
    if not a.child and not a.dry_run and "loop" in impls:
        if left < RESERVE_S["child"]:
            res["loop_cmdbuf"] = f"skipped: time budget ({left:.0f} s left)"
        else:   # the loop with command buffers, in a process of its own, in the time left
            env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "")
                                              + " --xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL").strip())
            sub = out.with_name(out.stem + "_cmdbuf.json")
            try:
                r = subprocess.run([sys.executable, __file__, "--child", "--impls", "loop", "--out", str(sub),
                                    "--reps", str(reps), "--budget-s", str(left - 20)], env=env, capture_output=True,
                                   text=True, timeout=max(left - 10, 1))
                err = r.stderr[-2000:] if r.returncode else None
            except subprocess.TimeoutExpired:
                err = "timed out"
            if sub.exists():
                for batch, cases in json.loads(sub.read_text())["cases"].items():
                    res["cases"].setdefault(batch, {}).update(
                        {k.replace("_loop", "_loop_cmdbuf"): v for k, v in cases.items() if k.endswith("_loop")})
            if err:
                res["loop_cmdbuf_error"] = err
        out.write_text(json.dumps(res, indent=1))
    res["wall_s"] = time.perf_counter() - t_start
    out.write_text(json.dumps(res, indent=1))
    print(json.dumps(res))


if __name__ == "__main__":
    main()
