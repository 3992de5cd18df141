import jax
import jax.numpy as jnp
import numpy as np
import pytest

from largead_jax.models.minkunet import MinkUNet
from largead_jax.models.sparse_layers import MaskedBatchNorm
from largead_jax.sparse.batch import CapacityError, build_batch
from largead_jax.sparse.kernel_map import OFFSETS_2, OFFSETS_3, blocks_from_pairs, strided_map, submanifold_map
from largead_jax.sparse import native
from largead_jax.sparse.ops import sparse_conv, sparse_conv_reference
from largead_jax.sparse.voxelize import grid_coords, key_step, pack, unique_voxels, unpack

G = 8  # dense grid side


def _random_sparse(rng, n_batch=1, occupancy=0.3):
    coords = []
    for b in range(n_batch):
        occ = np.argwhere(rng.random((G, G, G)) < occupancy)
        coords.append(np.concatenate([np.full((len(occ), 1), b), occ], 1))
    return np.concatenate(coords).astype(np.int64)


def _dense(coords, feats, n_batch):
    d = np.zeros((n_batch, G, G, G, feats.shape[1]), np.float32)
    d[coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3]] = feats
    return jnp.asarray(d)


def _kernel(W, offsets, base):
    """Dense (kx, ky, kz, Cin, Cout) kernel with kernel[off + base] = W[k]."""
    size = int(offsets.max() - offsets.min() + 1)
    k = jnp.zeros((size,) * 3 + tuple(W.shape[1:]), jnp.float32)
    for i, off in enumerate(offsets):
        k = k.at[tuple(off + base)].set(W[i])
    return k


DN = ("NXYZC", "XYZIO", "NXYZC")


def _sub_dense(d, W):
    return jax.lax.conv_general_dilated(d, _kernel(W, OFFSETS_3, 1), (1, 1, 1), "SAME", dimension_numbers=DN)


@pytest.fixture(params=["xla", "native"])
def impl(request):
    """Both conv implementations: the pure-XLA blocked loop and the native CPU kernels."""
    if request.param == "native" and not native.available(jnp.float32):
        pytest.skip("native kernels unavailable (no C++ compiler?)")
    return request.param


def _maps(km):
    return jnp.asarray(km.in_idx), jnp.asarray(km.out_idx), jnp.asarray(km.offset)


def test_keys_roundtrip_and_range():
    c = np.array([[0, 0, 0, 0], [3, 32767, 5, 9], [4095, 1, 2, 3]])
    np.testing.assert_array_equal(unpack(pack(c)), c)
    with pytest.raises(ValueError, match="key range"):
        pack(np.array([[0, 40000, 0, 0]]))


def test_submanifold_pairs_match_brute_force():
    rng = np.random.default_rng(0)
    c = _random_sparse(rng, 2)
    km = submanifold_map(c, block=16)
    pairs = {(int(i), int(o), int(k)) for i, o, k in zip(km.in_idx.ravel(), km.out_idx.ravel(),
                                                          np.repeat(km.offset, 16)) if i < len(c)}
    where = {tuple(v): n for n, v in enumerate(c.tolist())}
    expect = set()
    for o, co in enumerate(c.tolist()):
        for k, off in enumerate(OFFSETS_3.tolist()):
            nb = (co[0], co[1] + off[0], co[2] + off[1], co[3] + off[2])
            if nb in where:
                expect.add((where[nb], o, k))
    assert pairs == expect and km.pairs == len(expect)
    # every block holds one offset; padding points at the zero row / dump row
    pad = km.in_idx == len(c)
    assert (km.out_idx[pad] == len(c)).all()

    # a voxel whose neighbour would leave the key range is refused, as packing that neighbour is
    with pytest.raises(ValueError, match="key range"):
        submanifold_map(np.array([[0, 32766, 0, 0]]), block=16)


def test_key_steps_are_the_packed_offsets():
    rng = np.random.default_rng(4)
    c = np.concatenate([rng.integers(0, 4096, (50, 1)), rng.integers(1, 32766, (50, 3))], 1)
    d = OFFSETS_3
    np.testing.assert_array_equal(pack(c)[:, None] + key_step(d)[None], pack((c[:, None] + np.pad(d, ((0, 0), (1, 0))))
                                                                             .reshape(-1, 4)).reshape(50, 27))


def test_blocks_group_pairs_by_offset_then_output_row_whatever_their_order():
    # (in, out, offset) pairs, 3 offsets, blocks of 2; expected by hand: offset 0 holds outputs 1, 4, 5
    # (two blocks), offset 1 none, offset 2 output 0; padding reads row n_in = 9, writes row n_out = 7
    pairs = [(3, 5, 0), (8, 0, 2), (2, 1, 0), (6, 4, 0)]
    want_in = [[2, 6], [3, 9], [8, 9], [9, 9]]
    want_out = [[1, 4], [5, 7], [0, 7], [7, 7]]
    for order in ([0, 1, 2, 3], [2, 3, 0, 1], [1, 0, 3, 2]):   # shuffled, and sorted: one result
        i, o, k = (np.array([pairs[j][f] for j in order]) for f in range(3))
        km = blocks_from_pairs(i, o, k, 3, 2, 9, 7, num_blocks=4)
        np.testing.assert_array_equal(km.in_idx, want_in)
        np.testing.assert_array_equal(km.out_idx, want_out)
        np.testing.assert_array_equal(km.offset, [0, 0, 2, -1])
        assert km.pairs == 4


# channel counts reach every register tiling of the native kernel: 16-column panels (3), 64 (64),
# 64 + a padded 16 (70), a padded 48 (37)
@pytest.mark.parametrize("block,cin,cout", [(4, 5, 3), (16, 5, 3), (64, 5, 3), (16, 20, 70), (64, 64, 64),
                                            (16, 3, 37)])
def test_submanifold_conv_equals_dense_conv_values_and_grads(block, cin, cout, impl):
    rng = np.random.default_rng(1)
    c = _random_sparse(rng, 2)
    x = rng.normal(size=(len(c), cin)).astype(np.float32)
    W = rng.normal(size=(27, cin, cout)).astype(np.float32)
    R = rng.normal(size=(len(c), cout)).astype(np.float32)
    km = submanifold_map(c, block=block)
    i, o, k = _maps(km)

    def sparse_loss(x, W):
        return (sparse_conv(x, W, i, o, k, len(c), impl=impl) * R).sum()

    def dense_loss(x, W):
        out = _sub_dense(_dense_j(c, x, 2), W)
        return (out[c[:, 0], c[:, 1], c[:, 2], c[:, 3]] * R).sum()

    out = sparse_conv(jnp.asarray(x), jnp.asarray(W), i, o, k, len(c), impl=impl)
    ref = _sub_dense(_dense(c, x, 2), jnp.asarray(W))[c[:, 0], c[:, 1], c[:, 2], c[:, 3]]
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(sparse_conv_reference(jnp.asarray(x), jnp.asarray(W), i, o, k, len(c)), ref,
                               rtol=1e-4, atol=1e-4)
    gs = jax.grad(sparse_loss, argnums=(0, 1))(jnp.asarray(x), jnp.asarray(W))
    gd = jax.grad(dense_loss, argnums=(0, 1))(jnp.asarray(x), jnp.asarray(W))
    for a, b in zip(gs, gd):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def _dense_j(coords, x, n_batch):
    d = jnp.zeros((n_batch, G, G, G, x.shape[1]), x.dtype)
    return d.at[coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3]].set(x)


def _assert_same_value_and_grads(sparse_fn, dense_fn, args, rng):
    """sparse_fn and dense_fn agree in value and in the gradients of a random projection."""
    ys, yd = sparse_fn(*args), dense_fn(*args)
    np.testing.assert_allclose(ys, yd, rtol=1e-4, atol=1e-4)
    R = jnp.asarray(rng.normal(size=ys.shape).astype(np.float32))
    argnums = tuple(range(len(args)))
    gs = jax.grad(lambda *a: (sparse_fn(*a) * R).sum(), argnums)(*args)
    gd = jax.grad(lambda *a: (dense_fn(*a) * R).sum(), argnums)(*args)
    for a, b in zip(gs, gd):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_strided_and_transposed_conv_equal_dense_convs(impl):
    rng = np.random.default_rng(2)
    c = _random_sparse(rng, 1, 0.4)
    x = jnp.asarray(rng.normal(size=(len(c), 4)).astype(np.float32))
    W = jnp.asarray(rng.normal(size=(8, 4, 6)).astype(np.float32))
    coarse, km = strided_map(c, block=8)

    def dense_down(x, W):
        d = jax.lax.conv_general_dilated(_dense_j(c, x, 1), _kernel(W, OFFSETS_2, 0), (2, 2, 2), "VALID",
                                         dimension_numbers=DN)
        return d[coarse[:, 0], coarse[:, 1], coarse[:, 2], coarse[:, 3]]

    _assert_same_value_and_grads(lambda x, W: sparse_conv(x, W, *_maps(km), len(coarse), impl=impl), dense_down,
                                 (x, W), rng)
    # transposed: coarse features back to the fine voxels through the same map, reversed (its dx
    # sums up to 8 fine voxels into each coarse one)
    xc = jnp.asarray(rng.normal(size=(len(coarse), 6)).astype(np.float32))
    Wt = jnp.asarray(rng.normal(size=(8, 6, 3)).astype(np.float32))

    def dense_up(xc, Wt):
        dc = jnp.zeros((1, G // 2, G // 2, G // 2, 6), jnp.float32)
        dc = dc.at[0, coarse[:, 1], coarse[:, 2], coarse[:, 3]].set(xc)
        flipped = _kernel(Wt[::-1], OFFSETS_2, 0)  # transposed conv = dilated input, flipped kernel
        up = jax.lax.conv_general_dilated(dc, flipped, (1, 1, 1), [(1, 1)] * 3, lhs_dilation=(2, 2, 2),
                                          dimension_numbers=DN)
        return up[0, c[:, 1], c[:, 2], c[:, 3]]

    _assert_same_value_and_grads(lambda xc, Wt: sparse_conv(xc, Wt, *_maps(km.transpose()), len(c), impl=impl),
                                 dense_up, (xc, Wt), rng)


def test_output_does_not_depend_on_voxel_order_and_padding_is_inert(impl):
    rng = np.random.default_rng(3)
    c = _random_sparse(rng, 1)
    n = len(c)
    x = rng.normal(size=(n, 4)).astype(np.float32)
    W = jnp.asarray(rng.normal(size=(27, 4, 4)).astype(np.float32))
    base = sparse_conv(jnp.asarray(x), W, *_maps(submanifold_map(c, 8)), n, impl=impl)
    perm = rng.permutation(n)
    permuted = sparse_conv(jnp.asarray(x[perm]), W, *_maps(submanifold_map(c[perm], 8)), n, impl=impl)
    np.testing.assert_allclose(permuted, base[perm], rtol=1e-5, atol=1e-5)
    # padded capacity: garbage in padding rows changes no valid output; padding outputs stay zero
    cap = n + 13
    xp = np.concatenate([x, rng.normal(size=(13, 4)).astype(np.float32) * 100])
    km = submanifold_map(c, 8, num_blocks=submanifold_map(c, 8).num_blocks + 5, n_in=cap)
    out = sparse_conv(jnp.asarray(xp), W, *_maps(km), cap, impl=impl)
    np.testing.assert_allclose(out[:n], base, rtol=1e-5, atol=1e-5)
    assert float(jnp.abs(out[n:]).max()) == 0.0


def test_masked_batchnorm_matches_numpy_over_valid_rows():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(20, 3)).astype(np.float32) * 3 + 1
    x[15:] = 1e3  # padding rows must not leak into the statistics
    mask = np.arange(20) < 15
    bn = MaskedBatchNorm()
    v = bn.init(jax.random.key(0), jnp.asarray(x), jnp.asarray(mask), False)
    y, upd = bn.apply(v, jnp.asarray(x), jnp.asarray(mask), False, mutable=["batch_stats"])
    mu, var = x[:15].mean(0), x[:15].var(0)
    np.testing.assert_allclose(y[:15], (x[:15] - mu) / np.sqrt(var + 1e-5), rtol=1e-4, atol=1e-4)
    assert float(jnp.abs(y[15:]).max()) == 0.0
    np.testing.assert_allclose(upd["batch_stats"]["mean"], 0.1 * mu, rtol=1e-5)
    np.testing.assert_allclose(upd["batch_stats"]["var"], 0.9 + 0.1 * var, rtol=1e-5)


def _scan(rng, n):
    """A small surface-like scan: points on a wavy ground and a wall."""
    xy = rng.uniform(-6, 6, size=(n, 2))
    z = 0.2 * np.sin(xy[:, 0]) - 1.5
    wall = rng.random(n) < 0.3
    z = np.where(wall, rng.uniform(-1.5, 1.0, n), z)
    xy[wall, 0] = 5.0
    return np.concatenate([xy, z[:, None]], 1).astype(np.float32)


def test_voxelisation_maps_points_to_their_voxel():
    rng = np.random.default_rng(5)
    pts = _scan(rng, 500)
    coords = grid_coords(pts, "cartesian", 0.25)
    vox, inv = unique_voxels(coords)
    np.testing.assert_array_equal(vox[inv], coords)
    assert len(np.unique(pack(np.concatenate([np.zeros((len(vox), 1), np.int64), vox], 1)))) == len(vox)
    cyl = grid_coords(pts, "cylindrical", (0.1, 1.0, 0.1))
    rho = np.hypot(pts[:, 0], pts[:, 1])
    np.testing.assert_array_equal(cyl[:, 0], np.floor(rho / 0.1).astype(int) - np.floor(rho / 0.1).astype(int).min())


def test_bucket_capacities_hold_the_batch_and_never_truncate():
    rng = np.random.default_rng(6)
    sb = build_batch([_scan(rng, 3000), _scan(rng, 2000)], levels=4, grid="cartesian", voxel_size=0.2)
    assert sb.point_mask.sum() == 5000 and sb.num_points == [3000, 2000]
    assert all(m.sum() == n for m, n in zip(sb.voxel_mask, sb.num_voxels))
    assert all(km.pairs <= km.in_idx.size for km in sb.sub + sb.down)
    with pytest.raises(CapacityError, match=r"3000 points exceed the point capacity 192.*model\.buckets"):
        build_batch([_scan(rng, 3000)], levels=4, grid="cartesian", voxel_size=0.2, buckets=(64,))
    scan = _scan(rng, 3000)
    nvox = len(unique_voxels(grid_coords(scan, "cartesian", 0.2))[0])
    with pytest.raises(CapacityError, match=rf"level 0 has {nvox} voxels, its capacity is 1024.*max_points_per_scan"):
        build_batch([scan], levels=4, grid="cartesian", voxel_size=0.2, buckets=(1024,))


def _run_unet(sbs, feats_list, variables=None):
    m = MinkUNet("minkunet18", width=0.25)
    outs = []
    for sb, feats in zip(sbs, feats_list):
        b = jax.tree_util.tree_map(jnp.asarray, sb.arrays())
        f = np.zeros((sb.capacity.points, feats.shape[1]), np.float32)
        f[: len(feats)] = feats
        if variables is None:
            variables = jax.jit(lambda f, b: m.init(jax.random.key(0), f, b, train=True))(jnp.asarray(f), b)
        apply = jax.jit(lambda v, f, b: m.apply(v, f, b, train=False))
        outs.append(np.asarray(apply(variables, jnp.asarray(f), b))[: len(feats)])
    return outs, variables


def test_minkunet_batch_of_two_equals_one_by_one():
    rng = np.random.default_rng(7)
    a, b = _scan(rng, 1500), _scan(rng, 1200)
    fa, fb = rng.random((1500, 2)).astype(np.float32), rng.random((1200, 2)).astype(np.float32)
    kw = dict(levels=5, grid="cartesian", voxel_size=0.1)
    (both,), variables = _run_unet([build_batch([a, b], **kw)], [np.concatenate([fa, fb])])
    (oa, ob), _ = _run_unet([build_batch([a], **kw), build_batch([b], **kw)], [fa, fb], variables)
    assert both.shape == (2700, MinkUNet("minkunet18", width=0.25).out_channels)
    np.testing.assert_allclose(both[:1500], oa, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(both[1500:], ob, rtol=1e-4, atol=1e-5)


def test_minkunet34_runs_and_has_the_res16unet34c_plan():
    rng = np.random.default_rng(8)
    sb = build_batch([_scan(rng, 800)], levels=5, grid="cartesian", voxel_size=0.2)
    b = jax.tree_util.tree_map(jnp.asarray, sb.arrays())
    m = MinkUNet("minkunet34", width=1.0)
    f = jnp.ones((sb.capacity.points, 1))
    shapes = jax.eval_shape(lambda: m.init(jax.random.key(0), f, b, train=True))
    blocks = [k for k in shapes["params"] if k.startswith("BasicBlock")]
    assert len(blocks) == 2 + 3 + 4 + 6 + 2 + 2 + 2 + 2
    out = jax.eval_shape(lambda v: m.apply(v, f, b, train=False), shapes)
    assert out.shape == (sb.capacity.points, 96)


def test_centre_offset_done_densely_equals_full_map(impl):
    rng = np.random.default_rng(9)
    c = _random_sparse(rng, 1)
    n = len(c)
    x = jnp.asarray(rng.normal(size=(n, 4)).astype(np.float32))
    W = jnp.asarray(rng.normal(size=(27, 4, 5)).astype(np.float32))
    full = sparse_conv(x, W, *_maps(submanifold_map(c, 8)), n, impl=impl)
    split = sparse_conv(x, W, *_maps(submanifold_map(c, 8, with_centre=False)), n, centre_mask=jnp.ones(n, bool),
                        impl=impl)
    np.testing.assert_allclose(split, full, rtol=1e-5, atol=1e-5)
    dense = _sub_dense(_dense(c, np.asarray(x), 1), W)[c[:, 0], c[:, 1], c[:, 2], c[:, 3]]
    np.testing.assert_allclose(split, dense, rtol=1e-4, atol=1e-4)
    # gradients through the dense centre term (its backward lives in the conv's custom vjp),
    # with two padding rows whose features must not reach dW and which get no dx
    R = jnp.asarray(rng.normal(size=(n, 5)).astype(np.float32))
    xp = jnp.concatenate([x, jnp.full((2, 4), 7.0)])
    km = submanifold_map(c, 8, n_in=n + 2, with_centre=False)
    mask = jnp.arange(n + 2) < n

    def split_loss(x, W):
        return (sparse_conv(x, W, *_maps(km), n + 2, centre_mask=mask, impl=impl)[:n] * R).sum()

    def dense_loss(x, W):
        return (_sub_dense(_dense_j(c, x, 1), W)[c[:, 0], c[:, 1], c[:, 2], c[:, 3]] * R).sum()

    gs = jax.grad(split_loss, argnums=(0, 1))(xp, W)
    gd = jax.grad(dense_loss, argnums=(0, 1))(x, W)
    np.testing.assert_allclose(gs[0][:n], gd[0], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(gs[0][n:], 0.0)
    np.testing.assert_allclose(gs[1], gd[1], rtol=1e-4, atol=1e-3)


def test_conv_under_vmap_equals_one_by_one(impl):
    # pretraining vmaps the model over shards: the native call runs once per shard there, and the
    # weight gradient sums over them
    rng = np.random.default_rng(11)
    scans = [_random_sparse(rng, 1) for _ in range(2)]
    cap = max(len(c) for c in scans) + 3
    nb = max(submanifold_map(c, 8).num_blocks for c in scans) + 2
    kms = [submanifold_map(c, 8, num_blocks=nb, n_in=cap) for c in scans]
    x = jnp.asarray(rng.normal(size=(2, cap, 6)).astype(np.float32))
    W = jnp.asarray(rng.normal(size=(27, 6, 20)).astype(np.float32))
    maps = [jnp.stack(m) for m in zip(*(_maps(km) for km in kms))]

    def loss(W, x, i, o, k):
        return jnp.sin(sparse_conv(x, W, i, o, k, cap, impl=impl)).sum()

    lv, gv = jax.vmap(jax.value_and_grad(loss), in_axes=(None, 0, 0, 0, 0))(W, x, *maps)
    for s in range(2):
        l1, g1 = jax.value_and_grad(loss)(W, x[s], *(m[s] for m in maps))
        np.testing.assert_allclose(lv[s], l1, rtol=1e-5)
        np.testing.assert_allclose(gv[s], g1, rtol=1e-5, atol=1e-5)


def test_native_build_failure_names_the_file_and_modes_are_checked(tmp_path, monkeypatch):
    if not native.available(jnp.float32):
        pytest.skip("native kernels unavailable (no C++ compiler?)")
    bad = tmp_path / "broken.cc"
    bad.write_text("this is not C++;\n")
    monkeypatch.setattr(native, "SOURCE", bad)
    monkeypatch.setenv("LARGEAD_NATIVE_CACHE", str(tmp_path / "cache"))
    with pytest.raises(native.NativeBuildError, match="broken.cc"):
        native.build()
    assert not list((tmp_path / "cache").glob("*.so"))  # no partial library left behind
    monkeypatch.setenv("LARGEAD_SPARSE_KERNEL", "fast")
    with pytest.raises(ValueError, match="LARGEAD_SPARSE_KERNEL"):
        native.mode()
    with pytest.raises(ValueError, match="impl"):
        sparse_conv(jnp.zeros((2, 1)), jnp.zeros((27, 1, 1)), jnp.zeros((1, 1), jnp.int32),
                    jnp.zeros((1, 1), jnp.int32), jnp.zeros((1,), jnp.int32), 2, impl="cuda")
    with pytest.raises(ValueError, match=r"x \(2, 3\) and weight \(27, 4, 1\)"):
        sparse_conv(jnp.zeros((2, 3)), jnp.zeros((27, 4, 1)), jnp.zeros((1, 1), jnp.int32),
                    jnp.zeros((1, 1), jnp.int32), jnp.zeros((1,), jnp.int32), 2, impl="native")
