"""Every config field and its default, in one place: `base_config()`.

Config files (configs/*.py) start from `base_config()` and change what their job needs; the
code reads fields directly (`config.pretrain.lr`), never with a fallback of its own, so a
default lives here only. Variants of a config file are selected by its argument, big_vision
style: `configs/multisource.py:smoke`, `configs/ablation.py:setting=full,row=f,seed=2`
(`parse_arg`).
"""
from __future__ import annotations

import ml_collections as mlc

# Defaults that library functions share with the config (their signatures read them here, so
# each is written once): SLIC's (SLidR's), the temporal segments', the bounded grid's
# (OpenPCDet's nuScenes range and voxel) and Robo3D's corruption seed.
SLIC = dict(n_segments=150, compactness=6.0, sigma=3.0)
TEMPORAL = dict(distance=0.25, iterations=200, max_tilt_deg=20.0, min_cluster_size=20, min_samples=5, voxel=0.15,
                frames=2, max_range=0.0)
GRID_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
GRID_VOXEL = (0.1, 0.1, 0.2)
ROBO3D_SEED = 1205

# The fields of every entry of config.data.sources (one schema for generated and real data).
#   name: "synthetic:<profile>", "nuscenes", a KITTI-format dataset name or "waymo"
#   root: dataset folder ("" for generated sources)
#   share: sampling weight among the sources
#   on_error: "raise" or "skip" (a bad frame becomes a counted, logged skip)
#   vfm_dir: SAM / SEEM masks computed offline (superpixels/vfm_files.py)
#   options: passed to the reader (synthetic: train_scenes, val_scenes, frames_per_scene, seed)


def synthetic_source(profile: str, train_scenes: int, val_scenes: int, frames_per_scene: int, share: float = 1.0,
                     seed: int = 0, sweeps: int = 1) -> mlc.ConfigDict:
    """An embedded procedural source (data/synthetic): scenes per split, frames per scene;
    sweeps > 1 aggregates each frame's earlier frames with a time_lag feature (detection)."""
    options = dict(train_scenes=train_scenes, val_scenes=val_scenes, frames_per_scene=frames_per_scene, seed=seed)
    return _source(f"synthetic:{profile}", "", share, "raise", "", {**options, **({"sweeps": sweeps} if sweeps > 1 else {})})


def dataset_source(name: str, root: str, share: float = 1.0, on_error: str = "raise", vfm_dir: str = "",
                   **options) -> mlc.ConfigDict:
    """A real dataset on disk: name "nuscenes", "semantickitti" (or another KITTI-format
    dataset), "waymo"; options go to its reader (e.g. split_file, label_map, sequences)."""
    return _source(name, str(root), share, on_error, str(vfm_dir), options)


def _source(name, root, share, on_error, vfm_dir, options) -> mlc.ConfigDict:
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    return mlc.ConfigDict(dict(name=name, root=root, share=float(share), on_error=on_error, vfm_dir=vfm_dir,
                               options=dict(options)))


def base_config() -> mlc.ConfigDict:
    c = mlc.ConfigDict()
    c.seed = 0
    # what the main command does after preparing the data: "pretrain" (then probe), or a
    # downstream job on the backbone named by downstream.checkpoint: "linear_probe",
    # "finetune", "robustness"
    c.job = "pretrain"
    # checkpoint: "" = pretrain in WORKDIR first (resuming); a checkpoint folder (WORKDIR/checkpoints
    # of a pretraining run); or "random" for a random-initialised backbone.
    # label_fraction: percent of the train split (1, 5, 10, 25, 100) by every k-th scene ("scenes",
    # nuScenes) or scan ("scans", KITTI); compare_random: also train a random-init backbone
    c.downstream = mlc.ConfigDict(dict(checkpoint="", label_fraction=100.0, fraction_mode="scenes",
                                       compare_random=True))
    # fine-tuning (downstream job "finetune"): all layers, CE + Lovasz, head at head_lr_mult x lr
    c.finetune = mlc.ConfigDict(dict(steps=150, batch_size=2, lr=2e-3, head_lr_mult=10.0, weight_decay=1e-4,
                                     lovasz_weight=1.0, max_points_per_scan=30000, crop="random", log_every=10,
                                     checkpoint_every=50,
                                     augment=mlc.ConfigDict(dict(rotate=True, flip=True, scale=(0.95, 1.05)))))
    # panoptic segmentation (job "panoptic"): the offset branch's loss weight; thing points whose
    # shifted positions fall in connected cluster_cell x cluster_cell cells (metres, bird's-eye
    # view) of one predicted class are one instance; label fractions to fine-tune at; the
    # minimum segment size of the panoptic scores (0: the source's protocol, 15 on nuScenes,
    # 50 on KITTI-format sets and Waymo, 30 on the embedded scenes: downstream/panoptic.py)
    c.panoptic = mlc.ConfigDict(dict(offset_weight=1.0, cluster_cell=0.3, fractions=(1.0, 5.0), min_points=0))
    # 3D detection (job "detection", model.arch="voxelnet"): CenterPoint's class groups (by name,
    # its six on nuScenes), target radius rules, loss weights (OpenPCDet's nuScenes CenterPoint,
    # whose export this backbone follows: 0.2 on cos / sin of the yaw, where CenterPoint's own
    # configs put it on the velocity; the localisation term at 0.25) and the decoding; neck and
    # head channels (the dense BEV convs are most of a CPU step: (32, 64) and 32 make it about
    # 4x cheaper)
    c.detection = mlc.ConfigDict(dict(
        fractions=(5.0, 10.0, 20.0), neck=(64, 128), head=64,
        groups=(("car",), ("truck", "construction_vehicle"), ("bus", "trailer"), ("barrier",),
                ("motorcycle", "bicycle"), ("pedestrian", "traffic_cone")),
        max_objects=500, min_radius=2, gaussian_overlap=0.1,
        code_weights=(1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2, 1.0, 1.0), loc_weight=0.25,
        # decoding as OpenPCDet's nuScenes CenterPoint: the top max_boxes peaks per head above
        # score_threshold, rotated BEV NMS (IoU > nms_iou suppresses; nms_iou=0 turns it off)
        # over at most nms_pre_max of them keeping nms_post_max; then the devkit's 500 per scan
        max_boxes=500, score_threshold=0.1, nms_iou=0.2, nms_pre_max=1000, nms_post_max=83,
        # training scans, as OpenPCDet's cbgs_voxel0075_res3d_centerpoint: flips of x and y,
        # rotation within +-pi/4 (radians), scaling, translation noise (m, per axis)
        augment=mlc.ConfigDict(dict(flip_x=True, flip_y=True, rotation=0.7853981633974483, scale=(0.9, 1.1),
                                    translate_std=0.5)),
        cbgs=True,    # class-balanced resampling of the training scans (OpenPCDet's BALANCED_RESAMPLING)
        # ground-truth sampling (OpenPCDet's gt_sampling: its SAMPLE_GROUPS, boxes of >= 5 points)
        gt_sampling=mlc.ConfigDict(dict(enabled=True, min_points=5))))
    # corrupted benchmark: Robo3D's seed; CE baseline "random_init" (embedded data) or
    # "minkunet18_nuscenes_c" (the published row, for real nuScenes); max_frames 0 = every val scan
    # corrupted_root: Robo3D's SemanticKITTI-C / nuScenes-C folder to score instead of generating
    c.robustness = mlc.ConfigDict(dict(seed=ROBO3D_SEED, baseline="random_init", max_frames=0, corrupted_root=""))
    # zero-shot segmentation (job "zeroshot", OpenScene's 3D distillation; schedule: finetune.*):
    # teacher "simulated" (the embedded scenes' stand-in for CLIP, downstream/language_teacher.py)
    # or "clip" (clip_weights: a local open_clip / OpenAI ViT checkpoint, .pt / .bin / .safetensors;
    # clip_activation "quick_gelu" for OpenAI's weights, "gelu" for open_clip's LAION ones;
    # bpe_vocab: CLIP's bpe_simple_vocab_16e6.txt.gz, "" = the installed open_clip's copy);
    # prompt: OpenScene's template; class_names: the prompts' names of classes 1.. of the source
    # (empty: the source's own names, underscores as spaces)
    c.zeroshot = mlc.ConfigDict(dict(teacher="simulated", clip_weights="", clip_activation="quick_gelu", bpe_vocab="",
                                     prompt="a {} in a scene", class_names=()))
    c.data = mlc.ConfigDict()
    c.data.dataset_dir = ""              # default: WORKDIR/data
    c.data.sources = mlc.ConfigDict()    # key -> synthetic_source(...) or dataset_source(...)
    c.data.superpixel_kinds = ("slic", "sam", "seem")  # prepared for every frame
    c.data.slic = mlc.ConfigDict(dict(SLIC))
    # prepared camera images and their superpixels (SLIC, imported SAM / SEEM masks) are made
    # and stored at a working resolution: an image of more pixels is shrunk (aspect kept) to
    # about this many, twice the pixels of the default pretrain.image_hw 160 x 288 (nuScenes'
    # 1600 x 900 becomes 228 x 405, a key frame prepares in under 2 s on one core:
    # experiments/bench_data.py); training resizes them to image_hw anyway. 0: full resolution
    c.data.image_max_pixels = 2 * 160 * 288
    c.data.prepare_workers = 0           # worker processes of prepare; 0: one per core this process may use
    # temporal segments (Sec. 4.3): RANSAC ground + HDBSCAN over `frames` aggregated frames
    c.data.temporal = mlc.ConfigDict(dict(enabled=True, **TEMPORAL))

    c.model = mlc.ConfigDict(dict(arch="minkunet34", width=1.0, embed_dim=64, in_features=("intensity",),
                                  grid="cylindrical", voxel_size=(0.1, 1.0, 0.1), levels=5,
                                  # arch="voxelnet" only: the bounded grid (x0, y0, z0, x1, y1, z1), m
                                  point_range=GRID_RANGE,
                                  # level-0 voxel capacities a batch may take: one compile each
                                  buckets=(16384, 32768, 65536, 131072),
                                  probe_buckets=(8192, 16384, 32768, 65536, 131072),
                                  # "bfloat16": bf16 products, fp32 accumulation and batch norm, in
                                  # the accelerator convs (sparse/table.py); the CPU kernels are fp32
                                  compute_dtype="float32",
                                  # precision of every float32 matmul and conv the job traces (JAX's
                                  # default on NVIDIA GPUs is TF32, a 10-bit mantissa): "highest" is
                                  # true fp32 (the CPU computes that either way), "high" 3-pass bf16,
                                  # "default" the platform's fastest
                                  matmul_precision="highest",
                                  # the sparse conv (sparse/ops.conv): "auto" = the native kernel on
                                  # CPU, the neighbour table on GPU / TPU; native | xla | table | pallas
                                  # force one (and enter the fingerprints, as every config key)
                                  sparse_kernel="auto",
                                  # "device": the host ships voxel coordinates and the jitted step
                                  # builds the neighbour tables (sparse/device_maps.py), for the
                                  # table / Pallas kernels of a GPU; "host": the loader builds every
                                  # map (the CPU kernels need its blocked pair lists); "auto":
                                  # device on an accelerator with a table kernel, else host
                                  maps="auto"))
    c.teacher = mlc.ConfigDict(dict(name="efficientnet_lite0", weights="default", endpoint="stage5"))
    c.pretrain = mlc.ConfigDict(dict(
        steps=200, batch_size=2, lr=1e-3, weight_decay=1e-4, warmup_frac=0.1, clip_norm=1.0,
        temperature=0.07,                 # tau of every InfoNCE (SLidR / SuperFlow)
        image_hw=(160, 288), cameras_per_scan=2,
        superpixel_kind="sam",            # the kind L_vfm / L_slic pools over
        id_mode="per_image",              # superpixel ids per image (SLidR) or per class (SuperFlow)
        max_superpixels_per_image=256,
        # sources of a batch's scans: "mixed" (drawn per scan by share), "per_batch" (one source per
        # batch), "fixed" (every batch holds share x batch_size scans of each source)
        mixing="mixed",
        misalignment_percent=0.0,         # camera-LiDAR extrinsics perturbed by p% (Table "sensors")
        max_temporal_segments=256,        # per temporal pair; more are dropped and counted
        temporal_points_per_scan=2048,    # L_tmp / L_p2s per-point terms on a sample of segmented points
        max_points_per_scan=0,            # > 0: crop each scan to this many points (counted in metrics)
        crop="random",                    # "random" subsample, "spatial" or "outer" region (train/augment.py)
        temporal_pairs=False,             # scans in pairs (t, t+n) even with no temporal loss on
        num_shards=1, num_devices=0,      # data parallelism: shards of the batch over devices (0 = all)
        augment=mlc.ConfigDict(dict(rotate=True, flip=True, scale=(0.95, 1.05), image_flip=True)),
        log_every=5, checkpoint_every=50, keep_checkpoints=2, prefetch=2,
        loader_workers=0,                 # > 0: batches (kernel maps) built by that many processes
        term_grad_norms=True))            # log steps: each term's backbone gradient norm (one backward each)
    # linear probe: frozen backbone + frozen BN, softmax regression head; source "" = the first.
    # Adam until the full training loss stops improving: checked every check_every steps, stopped
    # after `patience` checks without a relative gain of `tolerance`, or after `steps`
    # max_points_per_scan > 0 crops the probe's scans (train and val; the score is then over the
    # kept points) for scans larger than model.probe_buckets hold
    c.probe = mlc.ConfigDict(dict(enabled=True, source="", steps=2000, lr=1e-2, check_every=100, tolerance=1e-3,
                                  patience=2, max_train_frames=0, max_points_per_scan=0, crop="random"))
    # a workdir holding checkpoints of another config: False refuses to resume (naming the keys
    # that differ); True moves them aside (checkpoints.stale-<time>) and starts over
    c.restart = False
    # multi-host: one process per host; without an address jax reads SLURM / cluster variables
    c.distributed = mlc.ConfigDict(dict(enabled=False, coordinator_address="", num_processes=1, process_id=0))
    # Eq. 12: each term's weight and switch. tmp / p2s read the temporal segments (batches become
    # pairs of frames t, t+n); cdp pools superpoints per VFM class (masks of `class_kind`) in each source.
    c.loss = mlc.ConfigDict(dict(
        vfm=mlc.ConfigDict(dict(enabled=True, weight=1.0)),
        tmp=mlc.ConfigDict(dict(enabled=True, weight=1.0)),
        p2s=mlc.ConfigDict(dict(enabled=True, weight=1.0)),
        cdp=mlc.ConfigDict(dict(enabled=True, weight=1.0, class_kind="seem", num_classes=16)),
        # PPKT's point-to-pixel loss (the point-wise baseline of Table "sensors"), on a sample of
        # matched points per scan
        ppkt=mlc.ConfigDict(dict(enabled=False, weight=1.0, points_per_scan=1024))))
    return c


def parse_arg(arg, **defaults) -> mlc.ConfigDict:
    """A config file's argument as typed fields (big_vision's convention): "smoke" or
    "smoke=True,seed=2". A bare name sets a boolean field; values take the type of the default."""
    out = mlc.ConfigDict(dict(defaults))
    for part in filter(None, (p.strip() for p in (arg or "").split(","))):
        key, eq, value = part.partition("=")
        if key not in defaults:
            raise ValueError(f"unknown config variant {key!r}: this config takes {sorted(defaults)}")
        kind = type(defaults[key])
        if not eq:
            if kind is not bool:
                raise ValueError(f"config variant {key!r} needs a value ({key}=...)")
            out[key] = True
        elif kind is bool:
            if value.lower() not in ("true", "false", "1", "0"):
                raise ValueError(f"config variant {key}={value!r}: expected True or False")
            out[key] = value.lower() in ("true", "1")
        else:
            out[key] = kind(value)
    return out


def embedded_config(profiles, smoke: bool = False) -> mlc.ConfigDict:
    """Pretraining on embedded profiles with equal shares. smoke shrinks every stage to seconds:
    a tiny MinkUNet-18, 6 steps, one small camera per scan, one scene of 4 frames per split."""
    c = base_config()
    scenes, val, frames = (1, 1, 4) if smoke else (6, 2, 8)
    c.data.sources = {p: synthetic_source(p, scenes, val, frames, share=1 / len(profiles)) for p in profiles}
    c.data.superpixel_kinds = ("sam", "seem")  # what the embedded jobs train on (the ablation adds slic)
    c.probe.source = profiles[0]
    if smoke:
        c.model.update(arch="minkunet18", width=0.25, buckets=(32768,))
        # no per-term gradient norms: a diagnostic whose extra backward is 12 s of compile here
        c.pretrain.update(steps=6, batch_size=2, image_hw=(96, 160), cameras_per_scan=1, log_every=2,
                          checkpoint_every=3, max_points_per_scan=20000, term_grad_norms=False)
        c.finetune.update(steps=6, max_points_per_scan=20000, log_every=2, checkpoint_every=3)
    else:
        c.model.update(arch="minkunet34", width=0.5, buckets=(32768, 65536))
        c.pretrain.update(max_points_per_scan=30000)  # nuScenes-sized scans keep a CPU step ~1-2 s
    if len(profiles) > 1:
        # L_cdp needs two sources in a shard, and temporal losses make scans come in pairs:
        # two pairs per batch, smaller crops to keep the step's cost
        c.pretrain.update(batch_size=4, max_points_per_scan=6000 if smoke else 15000)
        if not smoke:  # four scans a step on 2 CPU cores: one camera each, 150 steps (~9 min)
            c.pretrain.update(cameras_per_scan=1, steps=150)
    return c
