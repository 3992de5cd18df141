"""VoxelNet (OpenPCDet's VoxelResBackBone8x): spconv's strided conv rule against a dense conv,
the grid batch, the network in every job's place, and the OpenPCDet export against a plain
PyTorch dense re-implementation of the backbone."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from largead_jax.sparse import grid_batch as gb
from largead_jax.sparse.kernel_map import blocks_from_pairs, conv_out_shape, conv_pairs
from largead_jax.sparse.ops import sparse_conv

SHAPE = (9, 12, 10)   # z, y, x


def _random_sites(rng, n=150, batch=2):
    cells = np.array(np.unravel_index(rng.choice(np.prod(SHAPE), n, replace=False), SHAPE)).T
    b = rng.integers(0, batch, n)
    return np.unique(np.concatenate([b[:, None], cells], 1), axis=0)


@pytest.mark.parametrize("kernel,stride,padding", gb.STRIDED)
def test_strided_maps_are_spconvs_rule_and_a_dense_conv(kernel, stride, padding):
    rng = np.random.default_rng(0)
    c = _random_sites(rng)
    x = rng.normal(size=(len(c), 3)).astype(np.float32)
    K = int(np.prod(kernel))
    W = rng.normal(size=(K, 3, 4)).astype(np.float32)
    out_shape = conv_out_shape(SHAPE, kernel, stride, padding)
    coarse, (i, o, k) = conv_pairs(c, kernel, stride, padding, out_shape)
    km = blocks_from_pairs(i, o, k, K, 16, len(c), len(coarse))
    got = np.asarray(sparse_conv(jnp.asarray(x), jnp.asarray(W), km.in_idx, km.out_idx, km.offset, len(coarse)))
    pads = [(p, p) for p in np.broadcast_to(padding, 3)]
    for b in range(2):
        dense = np.zeros((1, 3) + SHAPE, np.float32)
        occ = np.zeros((1, 1) + SHAPE, np.float32)
        sel = c[:, 0] == b
        dense[0, :, c[sel, 1], c[sel, 2], c[sel, 3]] = x[sel]
        occ[0, 0, c[sel, 1], c[sel, 2], c[sel, 3]] = 1
        w = jnp.asarray(W.reshape(*kernel, 3, 4).transpose(4, 3, 0, 1, 2))   # OIDHW
        ref = jax.lax.conv_general_dilated(dense, w, tuple(np.broadcast_to(stride, 3)), pads)
        act = jax.lax.conv_general_dilated(occ, jnp.ones((1, 1) + tuple(kernel)), tuple(np.broadcast_to(stride, 3)), pads)
        assert tuple(ref.shape[2:]) == out_shape
        want = set(map(tuple, np.argwhere(np.asarray(act)[0, 0] > 0)))       # outputs that read an active input
        rows = np.flatnonzero(coarse[:, 0] == b)
        assert set(map(tuple, coarse[rows, 1:].tolist())) == want
        np.testing.assert_allclose(got[rows], np.asarray(ref)[0][:, coarse[rows, 1], coarse[rows, 2], coarse[rows, 3]].T,
                                   rtol=1e-4, atol=1e-4)


def test_grid_batch_levels_shapes_and_range():
    shapes = gb.level_shapes(gb.DEFAULT_RANGE, gb.DEFAULT_VOXEL)
    assert shapes == [(41, 1024, 1024), (21, 512, 512), (11, 256, 256), (5, 128, 128), (2, 128, 128)]  # OpenPCDet's
    rng = np.random.default_rng(1)
    pts = rng.uniform(-3, 3, size=(500, 3)) * [1, 1, 0.5]
    pts[:5] = [60.0, 0, 0]                                                    # outside the range: no voxel, counted
    sb = gb.build_grid_batch([pts, pts[100:]], (-4, -4, -2, 4, 4, 2), (0.2, 0.2, 0.2), buckets=(4096,))
    assert sb.outside == 5 and len(sb.coords) == 5 and len(sb.sub) == 4 and len(sb.down) == 4
    assert (sb.point_voxel[:5] == sb.capacity.voxels[0]).all()
    for l, par in enumerate(sb.parents):   # each voxel's parent is a voxel of the next level that reads it
        n = sb.num_voxels[l]
        has = par[:n] < sb.capacity.voxels[l + 1]
        real = sb.down[l].in_idx[sb.down[l].offset >= 0]
        assert not np.isin(np.flatnonzero(~has), real).any()   # none only where the strided conv reads no voxel
        c, pc = sb.coords[l][:n][has], sb.coords[l + 1][par[:n][has]]
        assert (c[:, 0] == pc[:, 0]).all()
        k, s, p = gb.STRIDED[l]
        tap = c[:, 1:] + np.asarray(p) - pc[:, 1:] * np.asarray(s)
        assert ((tap >= 0) & (tap < np.asarray(k))).all()


def _scan():
    from largead_jax.data import load_source

    f = load_source("synthetic:nuscenes_like", num_scenes=1, frames_per_scene=1, seed=2, cameras=False)[0]
    keep = (np.abs(f.points[:, :2]) < 4.8).all(1)
    return f.points[keep], f.features[keep][:, :1] / 255.0


RANGE, VOXEL = (-4.8, -4.8, -5.0, 4.8, 4.8, 3.0), (0.1, 0.1, 0.2)   # 41 z cells, as nuScenes


def _init_random_stats(variables, rng):
    """Batch statistics away from their init values, so that the export must carry them."""
    def f(path, v):
        name = path[-1].key
        return rng.uniform(0.5, 2.0, v.shape).astype(np.float32) if name == "var" else \
            rng.normal(0, 0.3, v.shape).astype(np.float32)
    return jax.tree_util.tree_map_with_path(f, variables)


def test_export_reproduces_the_backbone_in_a_dense_torch_net(tmp_path):
    torch = pytest.importorskip("torch")
    import torch.nn.functional as F

    from largead_jax.export import openpcdet_state_dict
    from largead_jax.models.voxelnet import VoxelNet
    from largead_jax.sparse.batch import point_features

    pts, feats = _scan()
    sb = gb.build_grid_batch([pts], RANGE, VOXEL, buckets=(8192, 16384, 32768))
    pf = point_features(feats, sb.capacity.points)
    net = VoxelNet()
    variables = net.init(jax.random.PRNGKey(0), pf, sb.arrays(), train=False)
    rng = np.random.default_rng(3)
    variables = {"params": jax.tree_util.tree_map(lambda v: v + rng.normal(0, 0.05, v.shape).astype(np.float32),
                                                  variables["params"]),
                 "batch_stats": _init_random_stats(variables["batch_stats"], rng)}
    feats_pt, vol = net.apply(variables, pf, sb.arrays(), train=False, volume=True)
    sd = openpcdet_state_dict(variables["params"], variables["batch_stats"])
    assert "backbone_3d.conv2.0.0.weight" in sd and sd["backbone_3d.conv2.0.0.weight"].shape == (32, 3, 3, 3, 16)
    assert sd["backbone_3d.conv_out.0.weight"].shape == (128, 3, 1, 1, 128)
    assert sd["backbone_3d.conv1.0.conv1.bias"].shape == (16,)
    path = tmp_path / "vn.pth"
    torch.save({"model_state": {k: torch.from_numpy(np.array(v)) for k, v in sd.items()}}, path)
    W = {k[len("backbone_3d."):]: v for k, v in torch.load(path)["model_state"].items()}

    # the dense re-implementation: a submanifold conv is a dense "same" conv masked to the active
    # voxels; a strided conv is a dense strided conv whose active outputs are those reading any
    # active input; BN in eval mode with the running statistics
    def conv(x, mask, key, stride=1, padding=1, sub=True):
        w = W[key + ".weight"].permute(0, 4, 1, 2, 3)          # spconv (O, kz, ky, kx, I) -> torch (O, I, D, H, W)
        y = F.conv3d(x, w, W.get(key + ".bias"), stride=stride, padding=padding)
        if sub:
            return y * mask, mask
        m = (F.conv3d(mask, torch.ones((1, 1) + tuple(w.shape[2:])), stride=stride, padding=padding) > 0).float()
        return y * m, m

    def bn(x, mask, key, relu=True):
        y = F.batch_norm(x, W[key + ".running_mean"], W[key + ".running_var"], W[key + ".weight"], W[key + ".bias"],
                         False, 0.0, 1e-3)
        return (F.relu(y) if relu else y) * mask

    def block(x, mask, key):
        y = bn(*conv(x, mask, key + ".conv1"), key + ".bn1")
        y = bn(*conv(y, mask, key + ".conv2"), key + ".bn2", relu=False)
        return F.relu(y + x) * mask

    shape = gb.grid_shape(RANGE, VOXEL)
    n0 = sb.num_voxels[0]
    c0 = torch.from_numpy(sb.coords[0][:n0].astype(np.int64))
    vox_in = np.zeros((sb.capacity.voxels[0], pf.shape[1]), np.float32)   # mean of the points' features per voxel
    cnt = np.zeros(sb.capacity.voxels[0])
    np.add.at(vox_in, sb.point_voxel[: len(pts)], pf[: len(pts)])
    np.add.at(cnt, sb.point_voxel[: len(pts)], 1)
    vox_in = (vox_in[:n0] / cnt[:n0, None]).astype(np.float32)
    x = torch.zeros((1, pf.shape[1]) + shape)
    x[0, :, c0[:, 1], c0[:, 2], c0[:, 3]] = torch.from_numpy(vox_in).T
    m = torch.zeros((1, 1) + shape)
    m[0, 0, c0[:, 1], c0[:, 2], c0[:, 3]] = 1
    with torch.no_grad():
        x = bn(*conv(x, m, "conv_input.0"), "conv_input.1")
        x = block(block(x, m, "conv1.0"), m, "conv1.1")
        for s, pad in ((2, 1), (3, 1), (4, (0, 1, 1))):
            y, m = conv(x, m, f"conv{s}.0.0", stride=2, padding=pad, sub=False)
            x = block(block(bn(y, m, f"conv{s}.0.1"), m, f"conv{s}.1"), m, f"conv{s}.2")
        y, m = conv(x, m, "conv_out.0", stride=(2, 1, 1), padding=0, sub=False)
        out = bn(y, m, "conv_out.1")
    n4 = sb.num_voxels[4]
    c4 = sb.coords[4][:n4]
    active = np.argwhere(m[0, 0].numpy() > 0)
    assert set(map(tuple, active.tolist())) == set(map(tuple, c4[:, 1:].tolist()))  # the same active set
    ref = out[0][:, c4[:, 1], c4[:, 2], c4[:, 3]].T.numpy()
    # to 1e-4 of the output's scale: 20 float32 layers summed in other orders (torch's dense
    # conv vs the gather-GEMM-scatter) differ by a few 1e-6 of it
    scale = np.abs(ref).max()
    assert scale > 0.1
    np.testing.assert_allclose(np.asarray(vol)[:n4], ref, rtol=0, atol=1e-4 * scale)
    assert np.isfinite(np.asarray(feats_pt)).all() and np.abs(np.asarray(feats_pt)[: len(pts)]).max() > 0


def test_export_command_writes_the_pth_and_refuses_other_archs(tmp_path):
    torch = pytest.importorskip("torch")
    from largead_jax import export
    from largead_jax.train.checkpoint import Checkpointer

    pts, feats = _scan()
    from largead_jax.models.voxelnet import VoxelNet
    from largead_jax.sparse.batch import point_features

    sb = gb.build_grid_batch([pts], RANGE, VOXEL, buckets=(8192, 16384, 32768))
    v = VoxelNet().init(jax.random.PRNGKey(0), point_features(feats, sb.capacity.points), sb.arrays(), train=False)
    for arch in ("voxelnet", "minkunet18"):
        ck = Checkpointer(tmp_path / arch, 1, 2)
        ck.save(1, {"params": {"backbone": v["params"]}, "batch_stats": {"backbone": v["batch_stats"]}},
                {"step": 1, "config": {"model.arch": arch, "model.point_range": list(RANGE)}}, force=True)
        ck.close()
    assert export.main(["--to", "openpcdet", str(tmp_path / "voxelnet"), str(tmp_path / "out" / "vn.pth")]) == 0
    state = torch.load(tmp_path / "out" / "vn.pth")["model_state"]
    assert len(state) == len(export.openpcdet_state_dict(v["params"], v["batch_stats"]))
    assert "POINT_CLOUD_RANGE: [-4.8, -4.8, -5.0, 4.8, 4.8, 3.0]" in (tmp_path / "out" / "vn.yaml").read_text()
    assert export.main(["--to", "openpcdet", str(tmp_path / "minkunet18"), str(tmp_path / "m.pth")]) == 1
    # an OUT the .yaml fragment would overwrite is refused before anything is written
    for name in ("vn.yaml", "vn.pt"):
        assert export.main(["--to", "openpcdet", str(tmp_path / "voxelnet"), str(tmp_path / "o2" / name)]) == 1
    assert not (tmp_path / "o2").exists()
    assert not (tmp_path / "m.pth").exists()
    assert export.main(["--to", "openpcdet", str(tmp_path / "nothing"), str(tmp_path / "m.pth")]) == 1


def _merge_as_openpcdet(config: dict, new: dict) -> dict:
    """OpenPCDet's merge of a config over another (pcdet/config.py merge_new_config): mappings
    merge key by key, anything else (lists included) replaces what was there."""
    for k, v in new.items():
        if isinstance(v, dict):
            _merge_as_openpcdet(config.setdefault(k, {}), v)
        else:
            config[k] = v
    return config


def _stock_centerpoint() -> dict:
    """The parts of OpenPCDet's cbgs_voxel01_res3d_centerpoint.yaml (with its nuScenes dataset
    config) that the fragment touches or must leave alone, as its documented values."""
    return {"CLASS_NAMES": ["car", "truck"],
            "DATA_CONFIG": {"POINT_CLOUD_RANGE": [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0], "MAX_SWEEPS": 10,
                            "DATA_PROCESSOR": [
                                {"NAME": "mask_points_and_boxes_outside_range", "REMOVE_OUTSIDE_BOXES": True},
                                {"NAME": "shuffle_points", "SHUFFLE_ENABLED": {"train": True, "test": True}},
                                {"NAME": "transform_points_to_voxels", "VOXEL_SIZE": [0.1, 0.1, 0.2],
                                 "MAX_POINTS_PER_VOXEL": 10, "MAX_NUMBER_OF_VOXELS": {"train": 60000, "test": 60000}}]},
            "MODEL": {"NAME": "CenterPoint", "VFE": {"NAME": "MeanVFE"}, "BACKBONE_3D": {"NAME": "VoxelResBackBone8x"},
                      "MAP_TO_BEV": {"NAME": "HeightCompression", "NUM_BEV_FEATURES": 256},
                      "BACKBONE_2D": {"NAME": "BaseBEVBackbone", "LAYER_NUMS": [5, 5]},
                      "DENSE_HEAD": {"NAME": "CenterHead", "SHARED_CONV_CHANNEL": 64}}}


@pytest.mark.parametrize("z_top, voxel, bev", [(3.0, 0.2, 256), (7.0, 0.2, 384), (3.0, 0.1, 128 * 4)])
def test_export_fragment_merges_into_openpcdets_centerpoint_config(z_top, voxel, bev):
    import yaml

    from largead_jax.export import config_fragment
    from largead_jax.sparse.grid_batch import level_shapes

    pr, vs = (-51.2, -51.2, -5.0, 51.2, 51.2, z_top), (0.1, 0.1, voxel)
    # 41 z cells give 2 at conv_out (spconv's rule, as the grid batch computes it), 61 give 3, 81 give 4
    assert 128 * level_shapes(pr, vs)[-1][0] == bev
    frag = yaml.safe_load(config_fragment({"model.point_range": pr, "model.voxel_size": vs}, "ckpt"))
    merged = _merge_as_openpcdet(_stock_centerpoint(), frag)
    assert merged["MODEL"]["MAP_TO_BEV"]["NUM_BEV_FEATURES"] == bev
    assert merged["DATA_CONFIG"]["POINT_CLOUD_RANGE"] == list(pr) and merged["DATA_CONFIG"]["MAX_SWEEPS"] == 10
    stock, procs = _stock_centerpoint()["DATA_CONFIG"]["DATA_PROCESSOR"], merged["DATA_CONFIG"]["DATA_PROCESSOR"]
    assert [p["NAME"] for p in procs] == [p["NAME"] for p in stock]      # the stock list, not a part of it
    assert procs[2] == {**stock[2], "VOXEL_SIZE": list(vs)} and procs[:2] == stock[:2]
    for k in ("BACKBONE_2D", "DENSE_HEAD"):
        assert merged["MODEL"][k] == _stock_centerpoint()["MODEL"][k]


def test_openpcdet_weights_come_back_to_the_bit_and_every_job_takes_them(tmp_path):
    torch = pytest.importorskip("torch")
    from largead_jax import export
    from largead_jax.models.voxelnet import VoxelNet
    from largead_jax.sparse.batch import point_features
    from largead_jax.train.checkpoint import load_backbone

    pts, feats = _scan()
    sb = gb.build_grid_batch([pts], RANGE, VOXEL, buckets=(8192, 16384, 32768))
    v = VoxelNet().init(jax.random.PRNGKey(0), point_features(feats, sb.capacity.points), sb.arrays(), train=False)
    rng = np.random.default_rng(5)
    params = jax.tree_util.tree_map(lambda a: np.asarray(a) + rng.normal(0, 0.1, a.shape).astype(np.float32),
                                    v["params"])
    stats = _init_random_stats(v["batch_stats"], rng)
    sd = export.openpcdet_state_dict(params, stats)
    # sd -> variables -> sd: every tensor equal to the bit
    p2, s2, kept = export.from_openpcdet(sd, v["params"], v["batch_stats"])
    assert kept == []
    again = export.openpcdet_state_dict(p2, s2)
    assert set(again) == set(sd) and all(np.array_equal(again[k], sd[k]) for k in sd)
    # the command: a .pth as OpenPCDet saves it (torch tensors under model_state) -> a checkpoint folder
    torch.save({"model_state": {k: torch.from_numpy(np.array(a)) for k, a in sd.items()}}, tmp_path / "opcd.pth")
    cfg = tmp_path / "cfg.py"
    cfg.write_text("from largead_jax.defaults import base_config\n\n\ndef get_config():\n    c = base_config()\n"
                   f"    c.model.update(arch='voxelnet', point_range={RANGE!r}, voxel_size={VOXEL!r}, "
                   "in_features=('intensity',), buckets=(8192, 16384, 32768))\n    return c\n")
    assert export.main(["--from", "openpcdet", str(tmp_path / "opcd.pth"), str(tmp_path / "ck"),
                        "--config", str(cfg)]) == 0
    bp, bs, meta = load_backbone(tmp_path / "ck")        # what downstream.checkpoint=DIR reads
    assert meta["config"]["model.arch"] == "voxelnet" and meta["kept_from_init"] == []
    back = export.openpcdet_state_dict(bp, bs)
    assert all(np.array_equal(back[k], sd[k]) for k in sd)
    # OpenPCDet's own conv_input reads 5 features (x, y, z, intensity, time): kept from init, named
    sd5 = dict(sd, **{"backbone_3d.conv_input.0.weight": np.zeros((16, 3, 3, 3, 5), np.float32)})
    torch.save({"model_state": {k: torch.from_numpy(np.array(a)) for k, a in sd5.items()}}, tmp_path / "o5.pth")
    assert export.main(["--from", "openpcdet", str(tmp_path / "o5.pth"), str(tmp_path / "ck5"), "--config", str(cfg)]) == 0
    meta5 = load_backbone(tmp_path / "ck5")[2]
    assert len(meta5["kept_from_init"]) == 1 and meta5["kept_from_init"][0].startswith("conv_input.0 (16, 3, 3, 3, 5)")
    # refused: a folder that is not empty, a state_dict of something else
    assert export.main(["--from", "openpcdet", str(tmp_path / "opcd.pth"), str(tmp_path / "ck"), "--config", str(cfg)]) == 1
    torch.save({"model_state": {"head.weight": torch.zeros(3)}}, tmp_path / "other.pth")
    assert export.main(["--from", "openpcdet", str(tmp_path / "other.pth"), str(tmp_path / "c2"), "--config", str(cfg)]) == 1
