"""Building blocks of the config files in configs/: the defaults every job shares.

Config files stay short and declarative (`get_config(arg)` with a "smoke" variant); what they
have in common lives here so that a default is changed in one place.
"""
from __future__ import annotations

import ml_collections as mlc


def synthetic_source(profile: str, train_scenes: int, val_scenes: int, frames_per_scene: int, share: float = 1.0,
                     seed: int = 0) -> mlc.ConfigDict:
    return mlc.ConfigDict(dict(name=f"synthetic:{profile}", root="", train_scenes=train_scenes,
                               val_scenes=val_scenes, frames_per_scene=frames_per_scene, share=share, seed=seed))


def dataset_source(name: str, root: str, share: float = 1.0, on_error: str = "raise", vfm_dir: str = "",
                   **options) -> mlc.ConfigDict:
    """A real dataset on disk: name "nuscenes", "semantickitti" (or another KITTI-format
    dataset), "waymo"; options go to its reader (e.g. split_file, label_map, sequences).
    on_error "skip" turns a bad frame into a counted, logged skip (DIR/data/.../skipped.json);
    vfm_dir holds SAM / SEEM masks computed offline (superpixels/vfm_files.py)."""
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    return mlc.ConfigDict(dict(name=name, root=str(root), share=share, on_error=on_error, vfm_dir=str(vfm_dir),
                               options=dict(options)))


def base_config() -> mlc.ConfigDict:
    c = mlc.ConfigDict()
    c.seed = 0
    # what the main command does after preparing the data: "pretrain" (then probe), or a
    # downstream job on the backbone named by downstream.checkpoint: "linear_probe",
    # "finetune", "robustness"
    c.job = "pretrain"
    # "": pretrain in WORKDIR first (resuming); a checkpoint folder (WORKDIR/checkpoints of a
    # pretraining run); or "random" for a random-initialised backbone
    # label_fraction: percent of the train split (1, 5, 10, 25, 100) by every k-th scene ("scenes",
    # nuScenes) or scan ("scans", KITTI); compare_random: also train a random-init backbone
    c.downstream = mlc.ConfigDict(dict(checkpoint="", label_fraction=100.0, fraction_mode="scenes",
                                       compare_random=True))
    # fine-tuning (downstream job "finetune"): all layers, CE + Lovasz, head at head_lr_mult x lr
    c.finetune = mlc.ConfigDict(dict(steps=150, batch_size=2, lr=2e-3, head_lr_mult=10.0, weight_decay=1e-4,
                                     lovasz_weight=1.0, max_points_per_scan=30000, log_every=10,
                                     checkpoint_every=50))
    # corrupted benchmark: Robo3D's seed; CE baseline "random_init" (embedded data) or
    # "minkunet18_nuscenes_c" (the published row, for real nuScenes)
    c.robustness = mlc.ConfigDict(dict(seed=1205, baseline="random_init", max_frames=0))  # 0 = every val scan
    c.data = mlc.ConfigDict()
    c.data.dataset_dir = ""              # default: WORKDIR/data
    c.data.sources = mlc.ConfigDict()    # key -> synthetic_source(...) or a real reader entry
    c.data.superpixels = ("slic", "sam", "seem")
    c.data.slic = mlc.ConfigDict(dict(n_segments=150, compactness=6.0, sigma=3.0))  # SLidR's
    c.data.prepare_workers = 2
    # temporal segments (Sec. 4.3): RANSAC ground + HDBSCAN over `frames` aggregated frames
    c.data.temporal = mlc.ConfigDict(dict(enabled=True, distance=0.25, iterations=200, max_tilt_deg=20.0,
                                          min_cluster_size=20, min_samples=5, voxel=0.15, frames=2, max_range=0.0))

    c.model = mlc.ConfigDict(dict(arch="minkunet34", width=1.0, embed_dim=64, in_features=("intensity",),
                                  grid="cylindrical", voxel_size=(0.1, 1.0, 0.1), levels=5,
                                  # level-0 voxel capacities a batch may take: one compile each
                                  buckets=(16384, 32768, 65536, 131072),
                                  probe_buckets=(8192, 16384, 32768, 65536, 131072)))
    c.teacher = mlc.ConfigDict(dict(name="efficientnet_lite0", weights="default", endpoint="stage5"))
    c.pretrain = mlc.ConfigDict(dict(
        steps=200, batch_size=2, lr=1e-3, weight_decay=1e-4, warmup_frac=0.1, clip_norm=1.0,
        temperature=0.07,                 # tau of every InfoNCE (SLidR / SuperFlow)
        image_hw=(160, 288), cameras_per_scan=2, superpixels="sam", id_mode="per_image",
        max_superpixels_per_image=256, mixing="mixed",
        misalignment_percent=0.0,         # camera-LiDAR extrinsics perturbed by p% (Table "sensors")
        max_temporal_segments=256,        # per temporal pair; more are dropped and counted
        temporal_points_per_scan=2048,    # L_tmp / L_p2s per-point terms on a sample of segmented points
        max_points_per_scan=0,            # > 0: random subsample per scan (counted in metrics)
        num_shards=1, num_devices=0,      # data parallelism: shards of the batch over devices (0 = all)
        augment=mlc.ConfigDict(dict(rotate=True, flip=True, scale=(0.95, 1.05), image_flip=True)),
        log_every=5, checkpoint_every=50, keep_checkpoints=2, prefetch=2))
    # linear probe (downstream issue): frozen backbone + frozen BN, softmax regression head
    c.probe = mlc.ConfigDict(dict(enabled=True, source="", steps=300, lr=1e-2, max_train_frames=0))
    # multi-host: one process per host; without an address jax reads SLURM / cluster variables
    c.distributed = mlc.ConfigDict(dict(enabled=False, coordinator_address="", num_processes=1, process_id=0))
    # Eq. 12: each term's weight and switch. tmp / p2s read the temporal segments (batches become
    # pairs of frames t, t+n); cdp pools superpoints per VFM class of `superpixels` in each source.
    c.loss = mlc.ConfigDict(dict(
        vfm=mlc.ConfigDict(dict(enabled=True, weight=1.0)),
        tmp=mlc.ConfigDict(dict(enabled=True, weight=1.0)),
        p2s=mlc.ConfigDict(dict(enabled=True, weight=1.0)),
        cdp=mlc.ConfigDict(dict(enabled=True, weight=1.0, superpixels="seem", num_classes=12))))
    return c


def embedded_config(profiles, arg=None) -> mlc.ConfigDict:
    """Pretraining on embedded profiles with equal shares; arg "smoke" shrinks every stage to
    seconds (a tiny MinkUNet-18, 6 steps, one small camera per scan)."""
    smoke = arg == "smoke"
    if arg not in (None, "", "smoke"):
        raise ValueError(f"unknown config variant {arg!r} (use ':smoke' or nothing)")
    c = base_config()
    scenes, val, frames = (1, 1, 4) if smoke else (6, 2, 8)
    c.data.sources = {p: synthetic_source(p, scenes, val, frames, share=1 / len(profiles)) for p in profiles}
    c.data.superpixels = ("sam", "seem")  # what the embedded jobs train on (the ablation adds slic)
    c.probe.source = profiles[0]
    if smoke:
        c.model.update(arch="minkunet18", width=0.25, buckets=(32768,))
        c.pretrain.update(steps=6, batch_size=2, image_hw=(96, 160), cameras_per_scan=1, log_every=2,
                          checkpoint_every=3, max_points_per_scan=20000)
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


def single_source_config(profile: str, arg=None) -> mlc.ConfigDict:
    return embedded_config((profile,), arg)
