"""3D object detection on the embedded nuScenes-like scenes: CenterPoint on a VoxelNet
(OpenPCDet's VoxelResBackBone8x at full width, so that the backbone exports to OpenPCDet),
fine-tuned from the checkpoint and from random init at each of detection.fractions of the train
scans; nuScenes mAP and NDS on the val scans, DIR/pictures/detection_<model>.png.

    python -m largead_jax.main --config configs/detection.py[:smoke] --workdir DIR \
        --config.downstream.checkpoint=PRETRAIN_DIR/checkpoints
The checkpoint must be a VoxelNet one: leaving it empty pretrains the VoxelNet in DIR first with
every LargeAD loss (resuming), as `--config.job=pretrain` on this config does. The embedded train
split has 48 scans: 5, 10 and 20% of them (every 20th, 10th, 5th scan) leave 3, 5 and 10.

Variants: `smoke` (CI: seconds); `small` (the table of docs/results/detection.md on 2 CPU cores: VoxelNet x0.25,
neck (32, 64) and head 32 (the dense BEV convs were most of a CPU step), 200 fine-tuning steps
per model; not exportable, OpenPCDet needs width 1).
"""
from largead_jax.defaults import embedded_config, parse_arg


def get_config(arg=None):
    a = parse_arg(arg, smoke=False, small=False)
    c = embedded_config(("nuscenes_like",), a.smoke)
    c.job = "detection"
    c.model.update(arch="voxelnet", width=0.25 if a.smoke else 1.0, grid="cartesian", voxel_size=(0.1, 0.1, 0.2),
                   point_range=(-51.2, -51.2, -5.0, 51.2, 51.2, 3.0), buckets=(32768, 65536, 98304),
                   probe_buckets=(16384, 32768, 65536))
    c.downstream.fraction_mode = "scans"
    c.detection.fractions = (25.0, 50.0) if a.smoke else (5.0, 10.0, 20.0)
    if a.smoke:
        c.detection.neck = (16, 32)
    elif a.small:
        c.model.width = 0.25
        c.detection.update(neck=(32, 64), head=32)
        c.finetune.update(steps=200, checkpoint_every=200)
    return c
