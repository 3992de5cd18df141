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


def base_config() -> mlc.ConfigDict:
    c = mlc.ConfigDict()
    c.seed = 0
    c.data = mlc.ConfigDict()
    c.data.dataset_dir = ""              # default: WORKDIR/data
    c.data.sources = mlc.ConfigDict()    # key -> synthetic_source(...) or a real reader entry
    c.data.superpixels = ("slic", "sam", "seem")
    c.data.slic = mlc.ConfigDict(dict(n_segments=150, compactness=6.0, sigma=3.0))  # SLidR's
    c.data.prepare_workers = 2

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
        max_superpixels_per_image=256, mixing="mixed", misalignment_percent=0.0,
        max_points_per_scan=0,            # > 0: random subsample per scan (counted in metrics)
        num_shards=1, num_devices=0,      # data parallelism: shards of the batch over devices (0 = all)
        augment=mlc.ConfigDict(dict(rotate=True, flip=True, scale=(0.95, 1.05), image_flip=True)),
        log_every=5, checkpoint_every=50, keep_checkpoints=2, prefetch=2))
    # linear probe (downstream issue): frozen backbone + frozen BN, softmax regression head
    c.probe = mlc.ConfigDict(dict(enabled=True, source="", steps=300, lr=1e-2, max_train_frames=0))
    # multi-host: one process per host; without an address jax reads SLURM / cluster variables
    c.distributed = mlc.ConfigDict(dict(enabled=False, coordinator_address="", num_processes=1, process_id=0))
    # Eq. 12: each term's weight and switch (temporal / multi-source terms join with their issue)
    c.loss = mlc.ConfigDict(dict(vfm=mlc.ConfigDict(dict(enabled=True, weight=1.0))))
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
    c.probe.source = profiles[0]
    if smoke:
        c.model.update(arch="minkunet18", width=0.25, buckets=(32768,))
        c.pretrain.update(steps=6, batch_size=2, image_hw=(96, 160), cameras_per_scan=1, log_every=2,
                          checkpoint_every=3, max_points_per_scan=20000)
    else:
        c.model.update(arch="minkunet34", width=0.5, buckets=(32768, 65536))
        c.pretrain.update(max_points_per_scan=30000)  # nuScenes-sized scans keep a CPU step ~1-2 s
    return c


def single_source_config(profile: str, arg=None) -> mlc.ConfigDict:
    return embedded_config((profile,), arg)
