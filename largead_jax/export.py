"""Hand a pretrained VoxelNet backbone to OpenPCDet for real-scale detection training.

    python -m largead_jax.export --to openpcdet WORKDIR/checkpoints OUT.pth [--step N]

writes OUT.pth, a PyTorch checkpoint {"model_state": state_dict} (what OpenPCDet's
`--pretrained_model` reads), with `backbone_3d.*` keys of `VoxelResBackBone8x` and spconv 2.x
weights `[out, kz, ky, kx, in]`, and OUT.yaml, the config fragment that uses it (the
checkpoint's voxel size and range). The per-point projection of pretraining (`point_out`) has
no OpenPCDet counterpart and is left out. conv_input's input channels are this project's point
features (`model.in_features` + an occupancy channel); OpenPCDet's MeanVFE feeds its own
(x, y, z, intensity, time on nuScenes), so its loader keeps the randomly initialised conv_input
where the counts differ (it loads only keys whose shapes agree) and takes every later layer.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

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


def openpcdet_state_dict(params, batch_stats) -> dict:
    """name -> numpy array, OpenPCDet's VoxelResBackBone8x keys (see the module text)."""
    try:
        width = int(np.asarray(params["conv_input"]["conv"]["kernel"]).shape[-1])
        out = int(np.asarray(params["conv_out"]["conv"]["kernel"]).shape[-1])
    except KeyError:
        raise ValueError("not a VoxelNet backbone (model.arch='voxelnet'): no conv_input / conv_out") from None
    if (width, out) != (CHANNELS[0], OUT):
        raise ValueError(f"OpenPCDet's VoxelResBackBone8x has 16 ... 128 channels; this backbone has {width} ... {out} "
                         "(model.width must be 1.0 to export)")
    sd = {}
    k3 = (3, 3, 3)

    def block(ours, theirs):
        for j in (1, 2):
            _conv(sd, f"{theirs}.conv{j}", params[ours][f"conv{j}"]["conv"], k3)
            _bn(sd, f"{theirs}.bn{j}", params[ours][f"conv{j}"]["bn"], batch_stats[ours][f"conv{j}"]["bn"])

    _conv(sd, "conv_input.0", params["conv_input"]["conv"], k3)
    _bn(sd, "conv_input.1", params["conv_input"]["bn"], batch_stats["conv_input"]["bn"])
    for b in range(2):
        block(f"conv1_{b}", f"conv1.{b}")
    for s in (2, 3, 4):
        _conv(sd, f"conv{s}.0.0", params[f"conv{s}_0"]["conv"], k3)
        _bn(sd, f"conv{s}.0.1", params[f"conv{s}_0"]["bn"], batch_stats[f"conv{s}_0"]["bn"])
        for b in (1, 2):
            block(f"conv{s}_{b}", f"conv{s}.{b}")
    _conv(sd, "conv_out.0", params["conv_out"]["conv"], (3, 1, 1))
    _bn(sd, "conv_out.1", params["conv_out"]["bn"], batch_stats["conv_out"]["bn"])
    return {PREFIX + k: v for k, v in sd.items()}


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m largead_jax.export", description=__doc__.split("\n\n")[0])
    ap.add_argument("--to", required=True, choices=["openpcdet"])
    ap.add_argument("checkpoint", help="WORKDIR/checkpoints of a pretraining run with model.arch='voxelnet'")
    ap.add_argument("out", help="the .pth to write (the .yaml fragment goes beside it)")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step (default: the newest intact one)")
    a = ap.parse_args(argv)
    from .train.checkpoint import CheckpointError

    try:
        sd = export_openpcdet(a.checkpoint, a.out, a.step)
    except (ValueError, OSError, CheckpointError) as e:
        print(f"export: {e}", file=sys.stderr)
        return 1
    print(f"wrote {a.out} ({len(sd)} tensors) and {Path(a.out).with_suffix('.yaml')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
