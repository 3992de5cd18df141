"""Hand a pretrained VoxelNet backbone to OpenPCDet for real-scale detection training.

    python -m largead_jax.export --to openpcdet WORKDIR/checkpoints OUT.pth [--step N]
    python -m largead_jax.export --from openpcdet IN.pth OUT_DIR [--config configs/detection.py]

writes OUT.pth, a PyTorch checkpoint {"model_state": state_dict} (what OpenPCDet's
`--pretrained_model` reads), with `backbone_3d.*` keys of `VoxelResBackBone8x` and spconv 2.x
weights `[out, kz, ky, kx, in]`, and OUT.yaml, the config fragment that uses it (the
checkpoint's voxel size and range). The per-point projection of pretraining (`point_out`) has
no OpenPCDet counterpart and is left out. conv_input's input channels are this project's point
features (`model.in_features` + an occupancy channel); OpenPCDet's MeanVFE feeds its own
(x, y, z, intensity, time on nuScenes), so its loader keeps the randomly initialised conv_input
where the counts differ (it loads only keys whose shapes agree) and takes every later layer.

--from reads such a state_dict back (an OpenPCDet-trained VoxelResBackBone8x, read without
torch) into OUT_DIR, a checkpoint folder every job takes as downstream.checkpoint: the same
rule the other way (conv_input loads where its channels agree with the config's point
features; point_out, which OpenPCDet lacks, comes from a fresh init of the config's seed).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .common.cli import config_from_file
from .models.voxelnet import CHANNELS, OUT

PREFIX = "backbone_3d."


def _conv(sd, key, p, kernel):
    """Our (K, in, out) kernel over taps row-major in (z, y, x) -> spconv's (out, kz, ky, kx, in)."""
    w = np.asarray(p["kernel"], np.float32)
    sd[key + ".weight"] = np.ascontiguousarray(w.reshape(*kernel, w.shape[1], w.shape[2]).transpose(4, 0, 1, 2, 3))
    if "bias" in p:
        sd[key + ".bias"] = np.asarray(p["bias"], np.float32)


def _bn(sd, key, p, s):
    sd[key + ".weight"] = np.asarray(p["scale"], np.float32)
    sd[key + ".bias"] = np.asarray(p["bias"], np.float32)
    sd[key + ".running_mean"] = np.asarray(s["mean"], np.float32)
    sd[key + ".running_var"] = np.asarray(s["var"], np.float32)
    sd[key + ".num_batches_tracked"] = np.zeros((), np.int64)


def _layers():
    """(OpenPCDet conv key, its BN key, our module path, kernel) of every conv + BN pair of
    VoxelResBackBone8x, in its order; our conv / BN are params[path]["conv"] / ["bn"]."""
    k3 = (3, 3, 3)
    yield "conv_input.0", "conv_input.1", ("conv_input",), k3
    for s in (1, 2, 3, 4):
        if s > 1:
            yield f"conv{s}.0.0", f"conv{s}.0.1", (f"conv{s}_0",), k3
        for b in ((0, 1) if s == 1 else (1, 2)):
            for j in (1, 2):
                yield f"conv{s}.{b}.conv{j}", f"conv{s}.{b}.bn{j}", (f"conv{s}_{b}", f"conv{j}"), k3
    yield "conv_out.0", "conv_out.1", ("conv_out",), (3, 1, 1)


def _at(tree, path):
    for k in path:
        tree = tree[k]
    return tree


def _check_width(params):
    try:
        width = int(np.asarray(params["conv_input"]["conv"]["kernel"]).shape[-1])
        out = int(np.asarray(params["conv_out"]["conv"]["kernel"]).shape[-1])
    except KeyError:
        raise ValueError("not a VoxelNet backbone (model.arch='voxelnet'): no conv_input / conv_out") from None
    if (width, out) != (CHANNELS[0], OUT):
        raise ValueError(f"OpenPCDet's VoxelResBackBone8x has 16 ... 128 channels; this backbone has {width} ... {out} "
                         "(model.width must be 1.0 to export)")


def openpcdet_state_dict(params, batch_stats) -> dict:
    """name -> numpy array, OpenPCDet's VoxelResBackBone8x keys (see the module text)."""
    _check_width(params)
    sd = {}
    for conv, bn, path, kernel in _layers():
        _conv(sd, conv, _at(params, path)["conv"], kernel)
        _bn(sd, bn, _at(params, path)["bn"], _at(batch_stats, path)["bn"])
    return {PREFIX + k: v for k, v in sd.items()}


def from_openpcdet(sd: dict, params, batch_stats, what: str = "state_dict"):
    """(params, batch_stats, layers left as they were) with every conv and BN of an OpenPCDet
    VoxelResBackBone8x state_dict (`backbone_3d.*` keys, or bare) written into a VoxelNet's
    variables (`params`, `batch_stats`: a template of width 1.0, e.g. freshly initialised).
    A conv whose shape differs (conv_input over other point features than the template's) keeps
    the template's weights and is named in the third value (its BN, of the same width, loads); point_out has no counterpart and
    always stays. The inverse of openpcdet_state_dict, to the bit."""
    import copy

    _check_width(params)
    sd = {k[len(PREFIX):] if k.startswith(PREFIX) else k: np.asarray(v) for k, v in sd.items()}
    missing = [k for conv, bn, _, _ in _layers() for k in (conv + ".weight", bn + ".weight", bn + ".bias",
                                                           bn + ".running_mean", bn + ".running_var") if k not in sd]
    if missing:
        raise ValueError(f"{what}: not a VoxelResBackBone8x state_dict: no {missing[:3]} (of {len(missing)} keys)")
    params, batch_stats = copy.deepcopy(params), copy.deepcopy(batch_stats)
    kept = []
    for conv, bn, path, kernel in _layers():
        ours, w = _at(params, path)["conv"], sd[conv + ".weight"]
        want = np.asarray(ours["kernel"]).shape
        mine = w.transpose(1, 2, 3, 4, 0).reshape(-1, w.shape[4], w.shape[0]) if w.ndim == 5 else None
        if mine is None or mine.shape != want or w.shape[1:4] != kernel:
            kept.append(f"{conv} {tuple(w.shape)} (this model: {want})")   # as OpenPCDet: shapes that agree only
        else:
            ours["kernel"] = mine.astype(np.float32)
            if "bias" in ours and conv + ".bias" in sd:
                ours["bias"] = sd[conv + ".bias"].astype(np.float32)
        p, st = _at(params, path)["bn"], _at(batch_stats, path)["bn"]
        p["scale"], p["bias"] = sd[bn + ".weight"].astype(np.float32), sd[bn + ".bias"].astype(np.float32)
        st["mean"], st["var"] = sd[bn + ".running_mean"].astype(np.float32), sd[bn + ".running_var"].astype(np.float32)
    return params, batch_stats, kept


# OpenPCDet's nuScenes data processor (dataset_configs/nuscenes_dataset.yaml), repeated whole:
# a list in a merged config replaces the stock list, so a fragment naming only the voxelisation
# would drop the range mask, the shuffle and the voxel caps
_PROCESSOR = ("        - NAME: mask_points_and_boxes_outside_range\n          REMOVE_OUTSIDE_BOXES: True\n"
              "        - NAME: shuffle_points\n          SHUFFLE_ENABLED: {{'train': True, 'test': True}}\n"
              "        - NAME: transform_points_to_voxels\n          VOXEL_SIZE: {vs}\n"
              "          MAX_POINTS_PER_VOXEL: 10\n"
              "          MAX_NUMBER_OF_VOXELS: {{'train': 60000, 'test': 60000}}\n")


def config_fragment(meta_config: dict, checkpoint: str) -> str:
    """The OpenPCDet YAML that uses the exported backbone (CenterPoint on nuScenes), to merge
    over the stock cbgs_voxel01_res3d_centerpoint.yaml: the checkpoint's range and voxel size, and
    the height-compressed BEV width they imply (conv_out's 128 channels x its z cells: 256 for
    nuScenes' 41 input z cells, 128 x 3 for 61)."""
    from .sparse.grid_batch import level_shapes

    pr = [float(v) for v in meta_config.get("model.point_range", (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0))]
    vs = [float(v) for v in meta_config.get("model.voxel_size", (0.1, 0.1, 0.2))]
    bev = OUT * level_shapes(pr, vs)[-1][0]
    return (f"# backbone pretrained by largead_jax ({checkpoint}); merge over OpenPCDet's\n"
            f"# cbgs_voxel01_res3d_centerpoint.yaml and train with\n"
            f"#   python train.py --cfg_file <the merged config> --pretrained_model <the .pth beside this file>\n"
            f"DATA_CONFIG:\n    POINT_CLOUD_RANGE: {pr}\n    DATA_PROCESSOR:\n{_PROCESSOR.format(vs=vs)}"
            f"MODEL:\n    NAME: CenterPoint\n    VFE:\n        NAME: MeanVFE\n"
            f"    BACKBONE_3D:\n        NAME: VoxelResBackBone8x\n"
            f"    MAP_TO_BEV:\n        NAME: HeightCompression\n        NUM_BEV_FEATURES: {bev}\n")


def export_openpcdet(checkpoint, out, step=None) -> dict:
    """Write OUT (.pth) and OUT with .yaml; returns the state_dict (numpy)."""
    from .train.checkpoint import load_backbone

    try:
        import torch
    except ImportError:
        raise SystemExit("export --to openpcdet needs PyTorch (pip install torch) to write a .pth") from None
    params, stats, meta = load_backbone(checkpoint, step)
    arch = meta.get("config", {}).get("model.arch")
    if arch is not None and arch != "voxelnet":
        raise ValueError(f"{checkpoint}: a {arch} checkpoint; OpenPCDet export takes model.arch='voxelnet' ones")
    out = Path(out)
    if out.suffix.lower() != ".pth":  # OUT.yaml goes beside it: an OUT named .yaml would be overwritten
        raise ValueError(f"{out}: the output must end in .pth (the config fragment is written beside it as "
                         f"{out.with_suffix('.yaml').name})")
    sd = openpcdet_state_dict(params, stats)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    torch.save({"model_state": {k: torch.from_numpy(np.array(v)) for k, v in sd.items()}, "epoch": 0,
                "source": f"largead_jax {checkpoint} step {meta.get('step')}"}, tmp)
    tmp.replace(out)   # never a half-written .pth under the final name
    out.with_suffix(".yaml").write_text(config_fragment(meta.get("config", {}), str(checkpoint)))
    return sd


def import_openpcdet(pth, out_dir, config) -> list:
    """Write OUT_DIR, a checkpoint folder every job takes as downstream.checkpoint, holding the
    VoxelResBackBone8x of an OpenPCDet checkpoint (`{"model_state": ...}` or a bare
    state_dict, read without torch) on a VoxelNet of `config` (model.point_range, voxel_size,
    in_features; width 1.0); returns the layers kept from a fresh init (see from_openpcdet)."""
    import jax

    from .common.fingerprint import flatten
    from .data import load_source
    from .models.torch_checkpoint import load_state_dict
    from .models.voxelnet import VoxelNet
    from .sparse import grid_batch as gb
    from .sparse.batch import point_features
    from .train.checkpoint import Checkpointer

    if config.model.arch != "voxelnet" or float(config.model.width) != 1.0:
        raise ValueError(f"--config: model.arch={config.model.arch!r}, width {config.model.width}; OpenPCDet's "
                         "backbone imports into model.arch='voxelnet' at width 1.0 (configs/detection.py)")
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise ValueError(f"{out}: exists and is not empty (the import writes a new checkpoint folder)")
    sd = load_state_dict(pth)   # a bare state_dict, or one under model_state (OpenPCDet's) / state_dict / model
    mc = config.model
    # the template: a VoxelNet of this config, initialised from its seed (point_out stays so)
    f = load_source("synthetic:nuscenes_like", num_scenes=1, frames_per_scene=1, cameras=False)[0]
    sb = gb.build_grid_batch([f.points], tuple(mc.point_range), tuple(mc.voxel_size), buckets=tuple(mc.buckets))
    x = point_features(np.zeros((len(f.points), len(mc.in_features)), np.float32), sb.capacity.points)
    v = jax.jit(lambda k: VoxelNet().init(k, x, sb.arrays(), train=False))(jax.random.key(int(config.seed)))
    v = jax.tree_util.tree_map(np.asarray, v)
    params, stats, kept = from_openpcdet(sd, v["params"], v["batch_stats"], str(pth))
    ck = Checkpointer(out, 1, 1)
    try:
        ck.save(0, {"params": {"backbone": params}, "batch_stats": {"backbone": stats}},
                {"step": 0, "config": {k: v for k, v in flatten(config).items()}, "imported_from": str(pth),
                 "kept_from_init": kept}, force=True)
    finally:
        ck.close()
    return kept


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m largead_jax.export", description=__doc__.split("\n\n")[0])
    way = ap.add_mutually_exclusive_group(required=True)
    way.add_argument("--to", choices=["openpcdet"], help="CHECKPOINT OUT.pth: our VoxelNet to OpenPCDet")
    way.add_argument("--from", dest="source", choices=["openpcdet"],
                     help="IN.pth OUT_DIR: OpenPCDet's VoxelResBackBone8x to a checkpoint folder of ours")
    ap.add_argument("checkpoint", help="--to: WORKDIR/checkpoints of a model.arch='voxelnet' run; --from: the .pth")
    ap.add_argument("out", help="--to: the .pth to write (the .yaml fragment goes beside it); --from: the folder")
    ap.add_argument("--step", type=int, default=None, help="--to: checkpoint step (default: the newest intact one)")
    ap.add_argument("--config", default="configs/detection.py",
                    help="--from: the config whose VoxelNet takes the weights (path[:arg]; default %(default)s)")
    a = ap.parse_args(argv)
    from .common.errors import ExpectedError

    try:
        if a.source:
            kept = import_openpcdet(a.checkpoint, a.out, config_from_file(a.config))
            print(f"wrote {a.out}" + (f"; kept from a fresh init: {', '.join(kept)}" if kept else ""))
            return 0
        sd = export_openpcdet(a.checkpoint, a.out, a.step)
    except (ValueError, OSError, ExpectedError) as e:
        print(f"export: {e}", file=sys.stderr)
        return 1
    print(f"wrote {a.out} ({len(sd)} tensors) and {Path(a.out).with_suffix('.yaml')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
