"""The accelerator formulations of the sparse conv (neighbour table, Pallas kernel in interpret
mode) against the dense conv, values and gradients; the per-platform choice inside one traced
program (a program lowered for cuda on this CPU machine has no while loop and no CPU kernel);
the tables of real-sized batches pair for pair, and whole networks' gradients in float64."""
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from largead_jax.sparse import native
from largead_jax.sparse.batch import ConvMap
from largead_jax.sparse.kernel_map import (CENTRE, OFFSETS_2, blocks_from_pairs, downsample, neighbour_table,
                                           submanifold_pairs)
from largead_jax.sparse.ops import conv
from largead_jax.sparse.table import mirror
from test_sparse import DN, G, _assert_same_value_and_grads, _dense_j, _kernel, _random_sparse, _sub_dense

IMPLS = ["table", "pallas", "xla"] + (["native"] if native.available(jnp.float32) else [])


def _sub_map(c, block=16):
    i, o, k = submanifold_pairs(c)
    keep = k != CENTRE
    km = blocks_from_pairs(i[keep], o[keep], k[keep], 27, block, len(c), len(c))
    return ConvMap(*(jnp.asarray(a) for a in (km.in_idx, km.out_idx, km.offset, neighbour_table(i, o, k, 27, len(c),
                                                                                               len(c)))))


def _down_map(c, block=8):
    coarse, (i, o, k) = downsample(c)
    km = blocks_from_pairs(i, o, k, 8, block, len(c), len(coarse))
    t, tt = neighbour_table(i, o, k, 8, len(c), len(coarse)), neighbour_table(o, i, k, 8, len(coarse), len(c))
    return coarse, ConvMap(*(jnp.asarray(a) for a in (km.in_idx, km.out_idx, km.offset, t, tt)))


def test_neighbour_table_by_hand():
    # three voxels in a row along z: the middle one sees both, each end one the middle
    c = np.array([[0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 2]])
    t = neighbour_table(*submanifold_pairs(c), 27, 3, 3)
    up, down = 14, 12  # offsets (0, 0, +1) and (0, 0, -1)
    assert t[1, up] == 2 and t[1, down] == 0 and t[0, up] == 1 and t[2, down] == 1
    assert (t[:, CENTRE] == [0, 1, 2]).all() and (t == 3).sum() == 27 * 3 - 7
    np.testing.assert_array_equal(t[:, ::-1][0, down], t[0, up])  # the mirror is the transpose


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("cin,cout", [(5, 3), (16, 40)])
def test_submanifold_conv_every_implementation_equals_dense(impl, cin, cout):
    rng = np.random.default_rng(11)
    c = _random_sparse(rng, 2)
    m = _sub_map(c)
    x = jnp.asarray(rng.normal(size=(len(c), cin)).astype(np.float32))
    W = jnp.asarray(rng.normal(size=(27, cin, cout)).astype(np.float32))
    mask = jnp.ones(len(c), bool)

    def dense(x, W):
        return _sub_dense(_dense_j(c, x, 2), W)[c[:, 0], c[:, 1], c[:, 2], c[:, 3]]

    _assert_same_value_and_grads(lambda x, W: conv(x, W, m, len(c), centre_mask=mask, impl=impl), dense, (x, W), rng)


@pytest.mark.parametrize("impl", IMPLS)
def test_strided_and_transposed_every_implementation_equal_dense(impl):
    rng = np.random.default_rng(12)
    c = _random_sparse(rng, 1, 0.4)
    coarse, m = _down_map(c)
    x = jnp.asarray(rng.normal(size=(len(c), 4)).astype(np.float32))
    W = jnp.asarray(rng.normal(size=(8, 4, 6)).astype(np.float32))

    def dense_down(x, W):
        d = jax.lax.conv_general_dilated(_dense_j(c, x, 1), _kernel(W, OFFSETS_2, 0), (2, 2, 2), "VALID",
                                         dimension_numbers=DN)
        return d[coarse[:, 0], coarse[:, 1], coarse[:, 2], coarse[:, 3]]

    _assert_same_value_and_grads(lambda x, W: conv(x, W, m, len(coarse), impl=impl), dense_down, (x, W), rng)
    xc = jnp.asarray(rng.normal(size=(len(coarse), 6)).astype(np.float32))
    Wt = jnp.asarray(rng.normal(size=(8, 6, 3)).astype(np.float32))

    def dense_up(xc, Wt):
        dc = jnp.zeros((1, G // 2, G // 2, G // 2, 6), jnp.float32).at[0, coarse[:, 1], coarse[:, 2], coarse[:, 3]].set(xc)
        up = jax.lax.conv_general_dilated(dc, _kernel(Wt[::-1], OFFSETS_2, 0), (1, 1, 1), [(1, 1)] * 3,
                                          lhs_dilation=(2, 2, 2), dimension_numbers=DN)
        return up[0, c[:, 1], c[:, 2], c[:, 3]]

    _assert_same_value_and_grads(lambda xc, Wt: conv(xc, Wt, m, len(c), transposed=True, impl=impl), dense_up,
                                 (xc, Wt), rng)


def test_bfloat16_products_stay_close_and_accumulate_in_float32():
    rng = np.random.default_rng(13)
    c = _random_sparse(rng, 2)
    m = _sub_map(c)
    x = jnp.asarray(rng.normal(size=(len(c), 32)).astype(np.float32))
    W = jnp.asarray(rng.normal(size=(27, 32, 32)).astype(np.float32) * 0.05)
    f32 = conv(x, W, m, len(c), impl="table")
    bf16 = conv(x, W, m, len(c), impl="table", compute_dtype="bfloat16")
    assert bf16.dtype == jnp.float32
    err = float(jnp.abs(bf16 - f32).max() / jnp.abs(f32).max())
    assert 1e-5 < err < 3e-2  # bf16's 8-bit mantissa, not fp32 and not garbage


def _minkunet34_program(platforms, impl=None, counter=None):
    from largead_jax.data import load_source
    from largead_jax.models.minkunet import MinkUNet
    from largead_jax.sparse.batch import build_batch

    f = load_source("synthetic:nuscenes_like", num_scenes=1, frames_per_scene=1, cameras=False)[0]
    sb = build_batch([f.points[:6000]])
    sp = jax.tree_util.tree_map(jnp.asarray, sb.arrays())
    x = jnp.ones((sb.capacity.points, 2))
    m = MinkUNet("minkunet34", 0.25)
    v = jax.eval_shape(lambda: m.init(jax.random.key(0), x, sp, train=True))

    def loss(p, bs):
        y, _ = m.apply({"params": p, "batch_stats": bs}, x, sp, train=True, mutable=["batch_stats"])
        return (y ** 2).mean()

    with native.configured(impl or "auto"):
        return jax.jit(jax.value_and_grad(loss)).trace(v["params"], v["batch_stats"]).lower(
            lowering_platforms=platforms).as_text()


def test_minkunet34_lowered_for_cuda_has_no_loop_and_no_cpu_kernel():
    gpu = _minkunet34_program(("cuda",))
    assert "stablehlo.while" not in gpu and "largead_gather" not in gpu
    assert gpu.count("stablehlo.dot_general") >= 3 * 56  # forward, dx, dW of MinkUNet-34's convs


def test_minkunet34_with_the_pallas_kernel_lowers_for_cuda_to_triton_calls_only(monkeypatch):
    """The Pallas path lowered for cuda from this CPU machine: Triton kernels, not the
    interpreter (which would be a while loop), one per conv and pass (forward, dx, dW), and no
    operand holding K x Cin gathered columns per row (what the table formulation builds)."""
    import re

    from largead_jax.sparse import ops

    calls = []
    real = ops.pallas_conv

    def counted(x, w, *a):
        calls.append((x.shape, w.shape))
        return real(x, w, *a)

    monkeypatch.setattr(ops, "pallas_conv", counted)
    gpu = _minkunet34_program(("cuda",), "pallas")
    convs = len(calls) // 2   # each conv traces both platform branches once
    assert convs >= 56
    assert gpu.count("__gpu$xla.gpu.triton") == 3 * convs
    assert "stablehlo.while" not in gpu and "largead_gather" not in gpu
    # 27 x Cin (or its padded Cin) is no channel count of the network; 8 x Cin could be one
    widths = {27 * c for (_, cin), (k, _, _) in calls if k == 27 for c in (cin, _pow2(cin))}
    shapes = {tuple(int(d) for d in m.split("x")) for m in re.findall(r"tensor<((?:\d+x)+)\w+>", gpu) for m in [m[:-1]]}
    wide = [sh for sh in shapes if len(sh) == 2 and sh[1] in widths and sh[0] > 1000]
    gathered = [sh for sh in shapes if len(sh) == 3 and sh[1] in (8, 27, 32) and sh[0] > 1000]
    assert wide == [] and gathered == [], (wide, gathered)


def test_table_backward_keeps_no_conv_s_gathered_rows_alive_from_the_forward():
    """Ten table convs in a chain, forward and backward compiled (the CPU proxy of the GPU
    program): the weight gradient's (n, K x Cin) gathers run in the backward, one at a time, so
    the temporaries hold a few of them, not one per conv (11.3 before the dependency on dy)."""
    from largead_jax.sparse.table import table_conv

    n, K, C, L = 20000, 27, 32, 10
    t = jnp.asarray(np.random.default_rng(0).integers(0, n + 1, size=(n, K)), jnp.int32)

    def f(x, ws):
        for w in ws:
            x = jax.nn.relu(table_conv(x, w, t, t))
        return (x ** 2).sum()

    c = jax.jit(jax.grad(f, argnums=(0, 1))).trace(jax.ShapeDtypeStruct((n, C), jnp.float32),
                                                   [jax.ShapeDtypeStruct((K, C, C), jnp.float32)] * L).lower().compile()
    assert c.memory_analysis().temp_size_in_bytes < 4 * n * K * C * 4


def _pow2(n):
    return max(16, 1 << max(0, int(n - 1).bit_length()))


@pytest.mark.parametrize("cin,cout,dtype", [(96, 80, "float32"), (130, 70, "float32"), (64, 64, "bfloat16")])
def test_pallas_kernel_tiles_channels_and_matches_the_table(cin, cout, dtype):
    """Cin and Cout over several tiles (64 channels each), the weight gradient's row chunks, and
    bf16 inputs with fp32 accumulation, against the table formulation (one gather, one matmul)."""
    from largead_jax.sparse.pallas_conv import pallas_conv
    from largead_jax.sparse.table import table_conv

    rng = np.random.default_rng(5)
    n_in, n_out, K = 300, 4200, 27   # 66 row tiles: more than one tile per weight-gradient chunk
    t = rng.integers(0, n_in, size=(n_out, K))
    t[rng.random((n_out, K)) < 0.7] = n_in
    tt = rng.integers(0, n_out, size=(n_in, K))
    tt[rng.random((n_in, K)) < 0.7] = n_out
    t, tt = jnp.asarray(t, jnp.int32), jnp.asarray(tt, jnp.int32)
    x = jnp.asarray(rng.normal(size=(n_in, cin)).astype(np.float32))
    w = jnp.asarray(rng.normal(size=(K, cin, cout)).astype(np.float32) * 0.1)
    dy = jnp.asarray(rng.normal(size=(n_out, cout)).astype(np.float32))
    got, vjp = jax.vjp(lambda x, w: pallas_conv(x, w, t, tt, True, dtype), x, w)
    want, vjp_ref = jax.vjp(lambda x, w: table_conv(x, w, t, tt, dtype), x, w)
    tol = 1e-5 if dtype == "float32" else 1e-2
    assert got.dtype == jnp.float32
    for a, b in zip((got, *vjp(dy)), (want, *vjp_ref(dy))):
        assert float(jnp.abs(a - b).max() / jnp.abs(b).max()) < tol


def test_sorting_rows_by_their_neighbour_mask_raises_the_useful_share():
    """On a real MinkUNet level-0 table: the share of the kernel's (row, offset) products that are
    real pairs, tiles in voxel order against tiles of rows sorted by mask."""
    from largead_jax.data import load_source
    from largead_jax.sparse.batch import build_batch
    from largead_jax.sparse.pallas_conv import useful_fraction

    f = load_source("synthetic:nuscenes_like", num_scenes=1, frames_per_scene=1, cameras=False)[0]
    sb = build_batch([f.points])
    n = int(sb.num_voxels[0])
    t = np.asarray(sb.sub[0].table)[:n]
    plain, srt = useful_fraction(t, t.max(), sort=False), useful_fraction(t, t.max(), sort=True)
    assert 0 < plain < srt <= 1 and srt > 1.3 * plain, (plain, srt)


def test_forcing_an_implementation_by_environment(tmp_path):
    code = ("import jax, jax.numpy as jnp, numpy as np\n"
            "from test_accelerator_path import _sub_map\nfrom test_sparse import _random_sparse\n"
            "from largead_jax.sparse.ops import conv\n"
            "c = _random_sparse(np.random.default_rng(0), 1)\nm = _sub_map(c)\n"
            "x = jnp.ones((len(c), 4)); w = jnp.ones((27, 4, 4))\n"
            "print(jax.jit(lambda x, w: conv(x, w, m, len(c), centre_mask=jnp.ones(len(c), bool))).lower(x, w)"
            ".as_text().count('largead_gather'))\n")
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).parent), JAX_PLATFORMS="cpu")
    counts = {}
    for mode in ("table", "native") if native.available(jnp.float32) else ("table",):
        r = subprocess.run([sys.executable, "-c", code], env=dict(env, LARGEAD_SPARSE_KERNEL=mode), capture_output=True,
                           text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        counts[mode] = int(r.stdout.strip().splitlines()[-1])
    assert counts["table"] == 0 and counts.get("native", 1) > 0


@pytest.mark.slow  # 50 s of CI for a benchmark script; run before taking it to a GPU (-m slow)
def test_the_gpu_benchmark_runs_dry_on_the_cpu(tmp_path):
    import json

    bench = Path(__file__).parents[1] / "experiments" / "bench_gpu.py"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, str(bench), "--dry-run", "--impls", "table", "--out",
                        str(tmp_path / "b.json")], env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    last = json.loads(r.stdout.strip().splitlines()[-1])
    assert last == json.loads((tmp_path / "b.json").read_text())  # the partial file ends as the result
    cases = last["cases"]["1scans"]
    assert cases["conv_l0_32_table"]["fwd_ms"] > 0 and cases["minkunet18_table"]["fwd_bwd_ms"] > 0
    assert cases["minkunet18_table"]["compiled_fwd_bwd_bytes"]["temp"] > 0
    assert cases["map_build_ms"] > cases["coords_build_ms"] > 0 and "conv_l0_32_torch_fp32" in cases
    assert cases["device_maps"]["build_ms"] > 0
    lines = [json.loads(s) for s in (tmp_path / "b.jsonl").read_text().splitlines()]   # one line per finished case
    assert [d["case"] for d in lines][:1] == ["1scans/device_maps"] and len(lines) == len(cases) - 3


def test_a_failing_gpu_benchmark_case_is_recorded_and_the_next_runs(tmp_path, monkeypatch):
    """One formulation that fails (Pallas not lowering, say) leaves an error line; the rest run;
    a case that cannot finish in the time left is skipped, named as such."""
    import json

    sys.path.insert(0, str(Path(__file__).parents[1] / "experiments"))
    import bench_gpu

    calls = []

    def conv_case(sb, lvl, c, impl, reps):
        calls.append((lvl, impl))
        if impl == "pallas":
            raise NotImplementedError("reduce_or")
        return {"fwd_ms": 1.0}

    monkeypatch.setattr(bench_gpu, "conv_case", conv_case)
    monkeypatch.setattr(bench_gpu, "minkunet_case", lambda *a: time.sleep(0.3) or {"fwd_bwd_ms": 2.0})
    monkeypatch.setattr(bench_gpu, "_importable", lambda name: False)
    monkeypatch.setattr(bench_gpu, "device_maps_case", lambda sb, reps: {"build_ms": 0.5})
    monkeypatch.setattr(bench_gpu, "RESERVE_S", {"conv": 0, "torch": 0, "minkunet": 0.2, "child": 1e9})
    monkeypatch.setattr(bench_gpu, "batches", lambda scans, dry: [(4, _FakeBatch(), {"map_build_ms": 1.0})])
    bench_gpu.main(["--impls", "pallas,table", "--out", str(tmp_path / "b.json"), "--budget-s", "0.45", "--reps", "1"])
    cases = json.loads((tmp_path / "b.json").read_text())["cases"]["4scans"]
    assert cases["conv_l0_32_pallas"] == {"error": "NotImplementedError: reduce_or"}
    assert cases["conv_l0_32_table"] == {"fwd_ms": 1.0} and cases["conv_l3_256_table"] == {"fwd_ms": 1.0}
    assert len(calls) == 4
    # the first network case starts (0.45 s left > 0.2), the second finds < 0.2 s left
    assert cases["minkunet34_pallas"] == {"fwd_bwd_ms": 2.0}
    assert cases["minkunet34_table"]["skipped"].startswith("time budget")


class _FakeBatch:
    sub = [None] * 4
    num_voxels = [10, 5, 3, 2]


# --- full depth: every map of a real-sized batch, and gradients through whole networks ---------

def _pairs_blocked(km, n_in, n_out, centre_rows=0):
    """(in, out, offset) of a blocked map; a 3x3x3 map's centre pairs (left to a dense matmul)
    added for its first `centre_rows` rows."""
    real = km.offset >= 0
    i, o = km.in_idx[real], km.out_idx[real]
    k = np.repeat(km.offset[real], km.in_idx.shape[1]).reshape(i.shape)
    keep = (i < n_in) & (o < n_out)
    got = set(zip(i[keep].tolist(), o[keep].tolist(), k[keep].tolist()))
    return got | {(r, r, CENTRE) for r in range(centre_rows)}


def _pairs_table(t, n_in, transposed=False):
    """The pairs a neighbour table (n_out, K) encodes; transposed: a table indexed by input."""
    rows, k = np.nonzero(t < n_in)
    other = t[rows, k]
    i, o = (rows, other) if transposed else (other, rows)
    return set(zip(i.tolist(), o.tolist(), k.tolist()))


def _minkunet_batch(n=3000):
    from largead_jax.data import load_source
    from largead_jax.sparse.batch import build_batch

    f = load_source("synthetic:nuscenes_like", num_scenes=1, frames_per_scene=1, cameras=False)[0]
    return build_batch([f.points[:n]], grid="cartesian", voxel_size=(0.2, 0.2, 0.2))


def _voxelnet_batch():
    from largead_jax.sparse import grid_batch as gb
    from test_voxelnet import RANGE, VOXEL, _scan

    return gb.build_grid_batch([_scan()[0]], RANGE, VOXEL, buckets=(8192, 16384, 32768))


@pytest.mark.parametrize("which", ["minkunet", "voxelnet"])
def test_every_table_of_a_real_batch_holds_exactly_the_blocked_maps_pairs(which):
    # the native and loop kernels run the blocked maps, the table and Pallas kernels the tables:
    # a pair missing or doubled in a table (its transpose, a 3x3x3 mirror, capacity padding)
    # shows here as a set difference, at every level of a full-depth batch
    sb = _minkunet_batch(20000) if which == "minkunet" else _voxelnet_batch()
    cap, n = sb.capacity.voxels, sb.num_voxels
    for l, km in enumerate(sb.sub):
        want = _pairs_blocked(km, cap[l], cap[l], centre_rows=n[l])
        assert _pairs_table(km.table, cap[l]) == want, f"3x3x3 table of level {l}"
        assert _pairs_table(mirror(km.table), cap[l], transposed=True) == want, f"mirrored table of level {l}"
    for l, km in enumerate(sb.down):
        want = _pairs_blocked(km, cap[l], cap[l + 1])
        assert len(want) > 0
        assert _pairs_table(km.table, cap[l]) == want, f"strided table {l} -> {l + 1}"
        assert _pairs_table(km.table_t, cap[l + 1], transposed=True) == want, f"transposed table {l + 1} -> {l}"


def _network_grads(which, impl, dtype, monkeypatch):
    """Gradients of sum(out ** 2), train mode, of a MinkUNet or VoxelNet at full depth."""
    from largead_jax.models.minkunet import MinkUNet
    from largead_jax.models.voxelnet import VoxelNet
    from largead_jax.sparse.batch import point_features

    monkeypatch.setenv("LARGEAD_SPARSE_KERNEL", impl)   # read when the program is traced
    sb = _voxelnet_batch() if which == "voxelnet" else _minkunet_batch()
    sp = jax.tree_util.tree_map(jnp.asarray, sb.arrays())
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(sb.capacity.points, 3))
    x = jnp.asarray(point_features(pts[:sum(sb.num_points)], sb.capacity.points), dtype)
    name = jnp.dtype(dtype).name
    net = VoxelNet(0.25, compute_dtype=name) if which == "voxelnet" else MinkUNet(which, 0.25, compute_dtype=name)
    v = jax.tree_util.tree_map(lambda a: a.astype(dtype), net.init(jax.random.key(0), x, sp, train=True))

    def loss(p):
        y, _ = net.apply({"params": p, "batch_stats": v["batch_stats"]}, x, sp, train=True, mutable=["batch_stats"])
        return (y ** 2).sum()

    return jax.jit(jax.grad(loss))(v["params"])


def _worst(a, b):
    """The largest difference of any leaf, relative to that leaf's largest entry."""
    pairs = [(np.asarray(p), np.asarray(q)) for p, q in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b))]
    # a conv bias ahead of a batch norm has a gradient of exactly zero, computed as rounding
    # noise: leaves are measured against at least a millionth of the largest gradient
    floor = 1e-6 * max(float(np.abs(q).max()) for _, q in pairs)
    return max(float(np.abs(p - q).max()) / max(float(np.abs(q).max()), floor) for p, q in pairs)


# MinkUNet-34 costs 68 s on 2 cores (the suite's budget): in the slow set; VoxelNet (28 s) runs always
@pytest.mark.parametrize("which", [pytest.param("minkunet34", marks=pytest.mark.slow), "voxelnet"])
def test_table_gradients_equal_the_blocked_kernels_through_a_whole_network(which, monkeypatch):
    # in float64 rounding cannot hide a wrong pair: the table and blocked formulations agree to
    # 1e-13 of each leaf through every conv, transposed conv and batch norm of the network
    # (in float32 both differ from each other by ~3e-5 through 40 batch norms, native and the
    # loop by ~1e-5: reordered sums, amplified, which is why the comparison is made here)
    with jax.enable_x64(True):
        table = _network_grads(which, "table", jnp.float64, monkeypatch)
        blocked = _network_grads(which, "xla", jnp.float64, monkeypatch)
    assert jax.tree_util.tree_structure(table) == jax.tree_util.tree_structure(blocked)
    assert _worst(table, blocked) < 1e-9


@pytest.mark.slow
@pytest.mark.skipif(not native.available(jnp.float32), reason="native kernels unavailable (no C++ compiler?)")
def test_native_and_table_gradients_agree_in_float32_through_minkunet34(monkeypatch):
    # the native kernel is float32 only: through MinkUNet-34's 40 batch norms the two differ by
    # reordered sums (measured 3e-5 of a leaf's largest entry, native and the loop 1e-5); a wrong
    # pair costs orders of magnitude more
    table = _network_grads("minkunet34", "table", jnp.float32, monkeypatch)
    ref = _network_grads("minkunet34", "native", jnp.float32, monkeypatch)
    assert _worst(table, ref) < 1e-3


def _cube_conv():
    """A 4 x 4 x 4 block of voxels, its 3x3x3 map, and unit features (8) and weights (8 -> 16)."""
    c = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3)
    c = np.c_[np.zeros(len(c), int), c]
    return c, _sub_map(c), jnp.ones((len(c), 8)), jnp.ones((27, 8, 16))


def test_matmul_precision_of_the_config_reaches_the_gpu_program(tmp_path):
    # JAX's GPU default multiplies float32 in TF32; model.matmul_precision="highest" (the default)
    # must show in the lowered cuda program's dots, "default" must leave them at the default
    from largead_jax.defaults import base_config

    c, m, x, W = _cube_conv()

    def lowered(precision):
        with jax.default_matmul_precision(precision):
            f = jax.jit(jax.grad(lambda x, W: conv(x, W, m, len(c), impl="table").sum(), argnums=(0, 1)))
            return f.trace(x, W).lower(lowering_platforms=("cuda",)).as_text()

    assert base_config().model.matmul_precision == "highest"
    high, default = lowered("highest"), lowered("default")
    assert high.count("HIGHEST") >= 3 and "HIGHEST" not in default     # forward, dx and dW


def test_the_configs_sparse_kernel_chooses_the_implementation_over_the_environment(monkeypatch):
    # model.sparse_kernel reaches every conv a job traces (main.run wraps it in native.configured);
    # "auto" leaves LARGEAD_SPARSE_KERNEL (benchmarks, tests outside a job) in charge
    from largead_jax.defaults import base_config

    c, m, x, W = _cube_conv()
    mask = jnp.ones(len(c), bool)

    def program():
        return jax.jit(lambda x, W: conv(x, W, m, len(c), centre_mask=mask)).trace(x, W).lower().as_text()

    assert base_config().model.sparse_kernel == "auto"
    monkeypatch.setenv("LARGEAD_SPARSE_KERNEL", "xla")
    with native.configured("table"):
        assert "stablehlo.while" not in program()          # the table: no loop, though the environment says xla
    with native.configured("auto"):
        assert "stablehlo.while" in program()               # auto: the environment's choice (the blocked loop)
    with pytest.raises(ValueError, match="model.sparse_kernel='nope'"):
        with native.configured("nope"):
            pass


# --- kernel maps built on the device ----------------------------------------------------------

def test_device_tables_equal_the_host_tables_at_every_level():
    """model.maps='device': the jitted program's tables (sort + binary search on the coordinates)
    equal the host's neighbour tables entry for entry, padding rows included, on a real 3-scan
    MinkUNet batch (5 levels: 3x3x3 tables, strided tables and their transposes)."""
    from largead_jax.data import load_source
    from largead_jax.sparse.batch import build_batch
    from largead_jax.sparse.device_maps import strided_tables, submanifold_table

    src = load_source("synthetic:nuscenes_like", num_scenes=1, frames_per_scene=3, cameras=False)
    sb = build_batch([src[i].points[:8000] for i in range(3)])
    C, M = [jnp.asarray(c) for c in sb.coords], [jnp.asarray(m) for m in sb.voxel_mask]
    subs, downs = jax.jit(lambda C, M: ([submanifold_table(c, m) for c, m in zip(C, M)],
                                        [strided_tables(C[l], M[l], C[l + 1], M[l + 1]) for l in range(len(C) - 1)]))(C, M)
    for l, t in enumerate(subs):
        np.testing.assert_array_equal(np.asarray(t), sb.sub[l].table)
    for l, (t, tt) in enumerate(downs):
        np.testing.assert_array_equal(np.asarray(t), sb.down[l].table)
        np.testing.assert_array_equal(np.asarray(tt), sb.down[l].table_t)


def test_device_tables_by_hand_at_the_key_range_edges():
    """Voxels at coordinate 0 and at the largest key coordinate (their outer neighbours are out
    of range: absent, not wrapped), in two scans that share coordinates (the batch index keeps
    them apart), and one padding row."""
    from largead_jax.sparse.device_maps import submanifold_table

    top = (1 << 15) - 1
    c = np.array([[0, 0, 0, 0], [0, 0, 0, 1], [1, 0, 0, 0], [1, top, top, top], [-1, -1, -1, -1]], np.int32)
    mask = np.array([True, True, True, True, False])
    t = np.asarray(submanifold_table(jnp.asarray(c), jnp.asarray(mask)))
    up, down, centre = 14, 12, 13   # offsets (0, 0, +1), (0, 0, -1)
    assert t[0, up] == 1 and t[1, down] == 0 and t[0, centre] == 0 and t[3, centre] == 3
    assert t[2, up] == 5 and (t[2] == 5).sum() == 26   # scan 1's voxel at (0, 0, 0) sees nothing of scan 0
    assert (t[3] == 5).sum() == 26 and (t[4] == 5).all()   # the corner voxel; the padding row reads the zero row
    assert (t[0] == 5).sum() == 25 and (t[1] == 5).sum() == 25


def test_a_batch_shipped_with_coordinates_completes_to_the_host_maps_and_refuses_the_cpu_kernels():
    """maps='device': the batch carries coordinates and no maps; with_device_maps (what the
    MinkUNet calls first) gives every ConvMap the host's tables; a conv over such a map runs the
    table formulation under 'auto' and refuses the CPU kernels, naming the setting."""
    from largead_jax.data import load_source
    from largead_jax.sparse.batch import build_batch
    from largead_jax.sparse.device_maps import with_device_maps

    f = load_source("synthetic:nuscenes_like", num_scenes=1, frames_per_scene=1, cameras=False)[0]
    hb, db = build_batch([f.points[:5000]]), build_batch([f.points[:5000]], maps="device")
    assert db.sub == [] and db.down == [] and hb.capacity == db.capacity
    ds = jax.tree_util.tree_map(jnp.asarray, db.arrays())
    assert ds.sub == () and ds.down == () and len(ds.coords) == 5
    full = jax.jit(with_device_maps)(ds)
    for got, want in zip(full.sub + full.down, hb.sub + hb.down):
        assert got.in_idx is None
        np.testing.assert_array_equal(np.asarray(got.table), want.table)
        if want.table_t is not None:
            np.testing.assert_array_equal(np.asarray(got.table_t), want.table_t)
    x = jnp.ones((hb.capacity.voxels[0], 4))
    w = jnp.asarray(np.random.default_rng(0).normal(size=(27, 4, 3)).astype(np.float32))
    mask = jnp.asarray(hb.voxel_mask[0])
    np.testing.assert_allclose(conv(x, w, full.sub[0], len(mask), centre_mask=mask, impl="auto"),
                               conv(x, w, hb.sub[0].conv_map(), len(mask), centre_mask=mask, impl="table"), rtol=1e-6)
    with pytest.raises(ValueError, match="model.maps='device'"):
        conv(x, w, full.sub[0], len(mask), centre_mask=mask, impl="xla")


@pytest.mark.slow  # a MinkUNet compiled twice; the maps' equality above is the fast check
def test_a_batch_shipped_with_coordinates_gives_the_same_network_output():
    """The same scans batched with host maps and with maps='device' (coordinates only, tables
    built inside the jitted forward): MinkUNet's output is identical through the table kernel;
    the CPU kernels refuse the device batch with a message naming the setting."""
    from largead_jax.data import load_source
    from largead_jax.models.minkunet import MinkUNet
    from largead_jax.sparse.batch import build_batch

    f = load_source("synthetic:nuscenes_like", num_scenes=1, frames_per_scene=1, cameras=False)[0]
    hb, db = build_batch([f.points[:5000]]), build_batch([f.points[:5000]], maps="device")
    assert db.sub == [] and db.down == [] and hb.capacity == db.capacity
    hs, ds = (jax.tree_util.tree_map(jnp.asarray, b.arrays()) for b in (hb, db))
    assert ds.sub == () and len(ds.coords) == 5
    x = jnp.asarray(np.random.default_rng(0).normal(size=(hb.capacity.points, 2)).astype(np.float32))
    m = MinkUNet("minkunet18", 0.25)
    with native.configured("table"):
        v = m.init(jax.random.key(0), x, hs, train=False)
        run = jax.jit(lambda v, x, sp: m.apply(v, x, sp, train=False))
        np.testing.assert_array_equal(np.asarray(run(v, x, hs)), np.asarray(run(v, x, ds)))
    with native.configured("xla"), pytest.raises(ValueError, match="model.maps='device'"):
        m.apply(v, x, ds, train=False)


def test_device_maps_with_a_cpu_kernel_is_refused_by_the_config_check():
    from largead_jax.config_check import problems
    from largead_jax.defaults import base_config

    c = base_config()
    c.model.maps = "device"
    c.model.sparse_kernel = "native"
    assert any(p.startswith("model.maps: 'device'") for p in problems(c))
    c.model.sparse_kernel = "table"
    assert not any(p.startswith("model.maps") for p in problems(c))


def test_maps_auto_means_device_tables_only_on_an_accelerator_with_a_table_kernel(monkeypatch):
    from largead_jax.defaults import base_config
    from largead_jax.train.scans import resolved_maps

    mc = base_config().model
    assert mc.maps == "auto" and resolved_maps(mc) == "host"   # this CPU: the native kernel's host maps
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert resolved_maps(mc) == "device"
    for key, value in (("sparse_kernel", "xla"), ("arch", "voxelnet")):
        other = mc.copy_and_resolve_references()
        other[key] = value
        assert resolved_maps(other) == "host"
    mc.maps = "host"
    assert resolved_maps(mc) == "host"
