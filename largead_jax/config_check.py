"""Config validation, before any work: types and ranges of the numeric fields, known names, and
the batch shapes the losses need. Every problem is collected, so one run names them all."""
from __future__ import annotations

import math
from pathlib import Path

from .common.errors import ExpectedError
from .data.sources import REGISTRY, is_synthetic
from .data.synthetic.profiles import PROFILES
from .models.backbones import ARCHS
from .models.teachers import TEACHERS, teacher_stride
from .superpixels.kinds import SUPERPIXEL_KINDS
from .train.augment import CROPS
from .train.objective import TERMS
from .train.shapes import batch_shape_problems

JOBS = ("prepare", "pretrain", "linear_probe", "finetune", "robustness", "panoptic", "detection", "zeroshot")


class ConfigError(ExpectedError, ValueError):
    """The config asks for something this code cannot do; the message lists every problem."""


def _get(config, dotted):
    v = config
    for k in dotted.split("."):
        v = v[k]
    return v


SEED_MAX = 2**32 - 1   # numpy's SeedSequence words; a larger seed overflowed after prepare
COUNT_MAX = 2**31 - 1  # every count and size is an int32 somewhere on the device
_INT_MIN = {  # integer fields and their smallest allowed value (at most COUNT_MAX, or _INT_MAX's)
    "seed": 0, "robustness.seed": 0, "pretrain.steps": 1, "pretrain.batch_size": 1, "pretrain.log_every": 1,
    "pretrain.checkpoint_every": 1,
    "pretrain.keep_checkpoints": 1, "pretrain.prefetch": 1, "pretrain.cameras_per_scan": 1,
    "pretrain.max_superpixels_per_image": 1, "pretrain.max_temporal_segments": 1, "pretrain.temporal_points_per_scan": 1,
    "pretrain.max_points_per_scan": 0, "pretrain.num_shards": 1, "pretrain.num_devices": 0, "pretrain.loader_workers": 0, "model.embed_dim": 1,
    "model.levels": 2, "finetune.steps": 1, "finetune.batch_size": 1, "finetune.log_every": 1,
    "finetune.checkpoint_every": 1, "finetune.max_points_per_scan": 0, "probe.steps": 1, "probe.check_every": 1,
    "probe.patience": 1, "probe.max_train_frames": 0, "panoptic.min_points": 0, "detection.max_objects": 1,
    "detection.min_radius": 0, "detection.max_boxes": 1, "detection.head": 1, "detection.nms_pre_max": 1,
    "detection.nms_post_max": 1, "detection.gt_sampling.min_points": 1, "probe.max_points_per_scan": 0, "robustness.max_frames": 0,
    "data.prepare_workers": 0, "data.image_max_pixels": 0, "loss.cdp.num_classes": 1, "loss.ppkt.points_per_scan": 1,
    "data.slic.n_segments": 1, "data.temporal.frames": 2, "data.temporal.iterations": 1,
    "data.temporal.min_cluster_size": 2, "data.temporal.min_samples": 1,
    "distributed.num_processes": 1, "distributed.process_id": 0,
}
_INT_MAX = {"seed": SEED_MAX, "robustness.seed": SEED_MAX, "data.slic.n_segments": 100_000, "data.temporal.frames": 100,
            "data.prepare_workers": 1024, "pretrain.cameras_per_scan": 64}
_FLOAT_RANGE = {  # float fields: (low, high, low inclusive)
    # InfoNCE's temperature: logits / t must stay finite in float32 (cosines lie in [-1, 1])
    "pretrain.lr": (0, math.inf, False), "pretrain.temperature": (1e-3, 100, True),
    "pretrain.clip_norm": (0, math.inf, False), "pretrain.weight_decay": (0, math.inf, True),
    "pretrain.warmup_frac": (0, 1, True), "pretrain.misalignment_percent": (0, 100, True),
    "model.width": (0, math.inf, False), "finetune.lr": (0, math.inf, False),
    "finetune.head_lr_mult": (0, math.inf, False), "finetune.weight_decay": (0, math.inf, True),
    "finetune.lovasz_weight": (0, math.inf, True), "probe.lr": (0, math.inf, False),
    "probe.tolerance": (0, 1, True), "downstream.label_fraction": (0, 100, False),
    "panoptic.offset_weight": (0, math.inf, True), "panoptic.cluster_cell": (0, math.inf, False),
    "detection.gaussian_overlap": (0, 1, False), "detection.loc_weight": (0, math.inf, True),
    "detection.score_threshold": (0, 1, True), "detection.nms_iou": (0, 1, True),
    "detection.augment.rotation": (0, math.pi, True), "detection.augment.translate_std": (0, 100, True),
    **{f"loss.{t}.weight": (0, math.inf, True) for t in TERMS},
    "data.slic.compactness": (0, math.inf, False), "data.slic.sigma": (0, math.inf, True),
    "data.temporal.distance": (0, math.inf, False), "data.temporal.voxel": (0, math.inf, False),
    "data.temporal.max_range": (0, math.inf, True), "data.temporal.max_tilt_deg": (0, 90, False),
}
MAX_IMAGE_SIDE = 8192  # pixels: beyond every automotive camera (Waymo's 1920, nuScenes' 1600)
# tuple fields, each checked as a whole below
_TUPLES = ("pretrain.image_hw", "model.voxel_size", "model.buckets", "model.probe_buckets", "model.point_range",
           "detection.code_weights", "detection.fractions", "detection.neck", "panoptic.fractions",
           "pretrain.augment.scale", "finetune.augment.scale", "detection.augment.scale")
_CHOICES = {
    "model.arch": ARCHS, "model.grid": ("cylindrical", "cartesian"), "teacher.name": TEACHERS,
    "pretrain.id_mode": ("per_image", "per_class"), "pretrain.mixing": ("mixed", "per_batch", "fixed"),
    "pretrain.crop": CROPS, "finetune.crop": CROPS, "probe.crop": CROPS,
    "downstream.fraction_mode": ("scenes", "scans"),
    "robustness.baseline": ("random_init", "minkunet18_nuscenes_c"), "pretrain.superpixel_kind": SUPERPIXEL_KINDS,
    "loss.cdp.class_kind": ("seem",),  # the kind whose masks carry classes
    "model.compute_dtype": ("float32", "bfloat16"),
    "model.matmul_precision": ("default", "high", "highest"),
    "model.sparse_kernel": ("auto", "native", "xla", "table", "pallas"),
    "model.maps": ("auto", "host", "device"),
    "zeroshot.teacher": ("simulated", "clip"),
    "zeroshot.clip_activation": ("quick_gelu", "gelu"),
}


def _number(v, integer: bool) -> bool:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    return float(v).is_integer() if integer else math.isfinite(v)


def problems(config) -> list[str]:
    """Everything wrong with `config`, as messages naming the key (empty: fine)."""
    out = []
    if config.job not in JOBS:
        out.append(f"job: {config.job!r} is not one of {JOBS}")
    for key, low in _INT_MIN.items():
        v, high = _get(config, key), _INT_MAX.get(key, COUNT_MAX)
        if not _number(v, True) or not low <= v <= high:
            out.append(f"{key}: {v!r} must be an integer in [{low}, {high}]")
    for key, (lo, hi, incl) in _FLOAT_RANGE.items():
        v = _get(config, key)
        ok = _number(v, False) and (v >= lo if incl else v > lo) and v <= hi
        if not ok:
            out.append(f"{key}: {v!r} must be a finite number in {'[' if incl else '('}{lo}, {hi}]")
    for key, choices in _CHOICES.items():
        v = _get(config, key)
        if v not in choices:
            out.append(f"{key}: {v!r} is not one of {tuple(choices)}")
    kinds = tuple(config.data.superpixel_kinds)
    if not kinds or any(k not in SUPERPIXEL_KINDS for k in kinds):
        out.append(f"data.superpixel_kinds: {kinds} must be a non-empty subset of {SUPERPIXEL_KINDS}")
    pc, lc = config.pretrain, config.loss
    if config.job != "prepare":
        if pc.superpixel_kind not in kinds:
            out.append(f"pretrain.superpixel_kind: {pc.superpixel_kind!r} is not prepared (data.superpixel_kinds {kinds})")
        if lc.cdp.enabled and lc.cdp.class_kind not in kinds:
            out.append(f"loss.cdp.class_kind: {lc.cdp.class_kind!r} is not prepared (data.superpixel_kinds {kinds})")
        if pc.id_mode == "per_class" and pc.superpixel_kind != "seem":
            out.append("pretrain.id_mode: 'per_class' pools masks by class; only 'seem' superpixels carry classes")
    if config.teacher.name in TEACHERS:
        try:
            teacher_stride(config.teacher.name, config.teacher.endpoint)
        except KeyError:
            out.append(f"teacher.endpoint: {config.teacher.endpoint!r} is not an endpoint of {config.teacher.name}")
    mc = config.model
    if mc.maps == "device" and (mc.arch == "voxelnet" or mc.sparse_kernel in ("native", "xla")):
        out.append(f"model.maps: 'device' builds the MinkUNet's neighbour tables only, which the 'table' and 'pallas' "
                   f"kernels read (and 'auto' on a GPU / TPU); arch {mc.arch!r} with sparse_kernel "
                   f"{mc.sparse_kernel!r} needs model.maps='host'")
    v = tuple(config.model.voxel_size)
    if not v or not all(_number(x, False) and x > 0 for x in v):
        out.append(f"model.voxel_size: {v} must be positive numbers")
    hw = tuple(pc.image_hw)
    if len(hw) != 2 or not all(_number(x, True) and 1 <= x <= MAX_IMAGE_SIDE for x in hw):
        out.append(f"pretrain.image_hw: {hw} must be (height, width), each in [1, {MAX_IMAGE_SIDE}]")
    else:
        mp = config.data.image_max_pixels
        if _number(mp, True) and 0 < mp < 0.9 * hw[0] * hw[1]:   # 0.9: the working size is rounded per side
            out.append(f"pretrain.image_hw {hw} ({hw[0] * hw[1]} pixels) is larger than data.image_max_pixels {mp}: "
                       "the prepared images would be enlarged for training; raise it, or 0 for full resolution")
    for key in ("model.buckets", "model.probe_buckets", "detection.neck"):
        v = tuple(_get(config, key))
        if not v or not all(_number(x, True) and 1 <= x <= COUNT_MAX for x in v):
            out.append(f"{key}: {v} must be integers in [1, {COUNT_MAX}]")
    for key in ("pretrain.augment.scale", "finetune.augment.scale", "detection.augment.scale"):
        v = tuple(_get(config, key))
        if len(v) != 2 or not all(_number(x, False) for x in v) or not 0 < v[0] <= v[1] <= 10:
            out.append(f"{key}: {v} must be (low, high) with 0 < low <= high <= 10")
    dc = config.distributed
    if _number(dc.process_id, True) and _number(dc.num_processes, True) and dc.process_id >= dc.num_processes:
        out.append(f"distributed.process_id: {dc.process_id} must be below distributed.num_processes "
                   f"{dc.num_processes}")
    if config.job == "detection" and config.model.arch != "voxelnet":
        out.append(f"model.arch: detection runs CenterPoint on a VoxelNet; set model.arch='voxelnet' (is "
                   f"{config.model.arch!r}; configs/detection.py does)")
    cw = tuple(config.detection.code_weights)
    if len(cw) != 10 or not all(_number(w, False) and w >= 0 for w in cw):
        out.append(f"detection.code_weights: {tuple(config.detection.code_weights)} must be 10 weights (offset x y, z, "
                   "log l w h, cos sin, vx vy)")
    fr = tuple(config.detection.fractions)
    if not fr or not all(_number(f, False) and 0 < f <= 100 for f in fr):
        out.append(f"detection.fractions: {fr} must be percentages in (0, 100]")
    if config.model.arch == "voxelnet":
        pr = tuple(config.model.point_range)
        if config.model.grid != "cartesian":
            out.append("model.grid: VoxelNet voxelises on a Cartesian grid; set model.grid='cartesian' and "
                       "model.voxel_size=(x, y, z), e.g. (0.1, 0.1, 0.2)")
        if len(pr) != 6 or not all(_number(v, False) for v in pr) or not all(a < b for a, b in zip(pr[:3], pr[3:])):
            out.append(f"model.point_range: {pr} must be (x0, y0, z0, x1, y1, z1) with x0 < x1, y0 < y1, z0 < z1")
    fr = tuple(config.panoptic.fractions)
    if not fr or not all(_number(f, False) and 0 < f <= 100 for f in fr):
        out.append(f"panoptic.fractions: {fr} must be percentages in (0, 100]")
    out += _zeroshot(config)
    out += _sources(config)
    out += batch_shape_problems(config)
    return out


def _zeroshot(config) -> list[str]:
    zc, out = config.zeroshot, []
    if config.job != "zeroshot":
        return out
    if "{}" not in str(zc.prompt):
        out.append(f"zeroshot.prompt: {zc.prompt!r} needs a {{}} where the class name goes")
    if zc.teacher == "clip" and not Path(str(zc.clip_weights)).is_file():
        out.append(f"zeroshot.clip_weights: {zc.clip_weights!r} is not a file; the 'clip' teacher reads a local "
                   "open_clip / OpenAI ViT checkpoint (.pt, .bin or .safetensors), nothing is downloaded")
    if zc.bpe_vocab and not Path(str(zc.bpe_vocab)).is_file():
        out.append(f"zeroshot.bpe_vocab: {zc.bpe_vocab!r} is not a file")
    names = tuple(zc.class_names)
    if names:
        from .downstream.target import probe_classes

        want = len(probe_classes(config)[0]) - 1
        if len(names) != want or not all(isinstance(n, str) and n for n in names):
            out.append(f"zeroshot.class_names: {len(names)} names given, the source has {want} classes besides the "
                       "ignore class (one non-empty name each, in its class order)")
    return out


def _sources(config) -> list[str]:
    out, srcs = [], config.data.sources
    if not srcs:
        return ["data.sources: no source configured"]
    for key, s in srcs.items():
        name = s.name
        if is_synthetic(name):
            if name.split(":", 1)[1] not in PROFILES:
                out.append(f"data.sources.{key}.name: unknown profile {name!r} (synthetic:{'|'.join(PROFILES)})")
            for f in ("train_scenes", "val_scenes", "frames_per_scene"):
                v = s.options.get(f)
                if not _number(v, True) or v < 1:
                    out.append(f"data.sources.{key}.options.{f}: {v!r} must be an integer >= 1")
        elif name not in REGISTRY:
            out.append(f"data.sources.{key}.name: unknown source {name!r}")
        elif not s.root:
            out.append(f"data.sources.{key}.root: {name} reads a dataset on disk; set its folder")
        vfm = [k for k in ("sam", "seem") if k in tuple(config.data.superpixel_kinds)]
        if vfm and name in REGISTRY and not s.vfm_dir:
            out.append(f"data.sources.{key}.vfm_dir: data.superpixel_kinds has {vfm}, whose masks a dataset source "
                       "reads from files (superpixels/vfm_files.py); set vfm_dir, or drop them from "
                       "data.superpixel_kinds (e.g. ('slic',))")
        seed = s.options.get("seed", 0) if hasattr(s.options, "get") else 0
        if not _number(seed, True) or not 0 <= seed <= SEED_MAX:
            out.append(f"data.sources.{key}.options.seed: {seed!r} must be an integer in [0, {SEED_MAX}]")
        if not _number(s.share, False) or s.share < 0:
            out.append(f"data.sources.{key}.share: {s.share!r} must be a number >= 0")
        if s.on_error not in ("raise", "skip"):
            out.append(f"data.sources.{key}.on_error: {s.on_error!r} is not 'raise' or 'skip'")
    if not any(_number(s.share, False) and s.share > 0 for s in srcs.values()):
        out.append("data.sources: at least one source needs a share > 0")
    if config.probe.source and config.probe.source not in srcs:
        out.append(f"probe.source: {config.probe.source!r} is not a key of data.sources {sorted(srcs)}")
    return out


def validate(config) -> None:
    """Raise ConfigError listing every problem of `config`."""
    found = problems(config)
    if len(found) == 1:
        raise ConfigError(f"invalid config: {found[0]}")
    if found:
        raise ConfigError("invalid config:\n  " + "\n  ".join(found))


def check_capacities(config, root) -> None:
    """Before pretraining starts, fail fast if a later stage's batches cannot fit their buckets:
    the largest prepared scan of each source, cropped as each stage crops it, batched as each
    stage batches it (pretraining over model.buckets, fine-tuning over model.buckets, the probe
    over model.probe_buckets). Raises CapacityError naming the stage and the keys to change."""
    import numpy as np

    from .prepared.cache import PreparedSource, load_json
    from .sparse.kernel_map import CapacityError
    from .train.augment import crop_indices
    from .train.scans import voxelise

    mc, pc, fc, prc = config.model, config.pretrain, config.finetune, config.probe
    rng = np.random.default_rng(0)

    def largest(src):
        counts = [load_json(src.dir / "done" / f"{it}.json", "done record")["feature_sums"]["count"] for it in src.items]
        return src[int(np.argmax(counts))].points

    def check(stage, points, cap, mode, copies, buckets, keys):
        keep = crop_indices(points, int(cap), rng, mode)
        p = points if keep is None else points[keep]
        try:
            voxelise([p] * copies, mc, buckets, keys=keys)
        except CapacityError as e:
            raise CapacityError(f"{stage}: {e}") from None

    target = config.probe.source or next(iter(config.data.sources))
    for key, s in config.data.sources.items():
        train = PreparedSource(root, "train", s.name)
        big = largest(train)
        if config.job == "pretrain" and s.share > 0:
            per = int(pc.batch_size) // int(pc.num_shards)
            check(f"pretraining on {key}", big, pc.max_points_per_scan, pc.crop, per, mc.buckets,
                  "model.buckets or pretrain.max_points_per_scan")
        if key != target:
            continue
        if config.job in ("pretrain", "linear_probe", "robustness"):
            val = largest(PreparedSource(root, "val", s.name))
            for split, pts in (("train", big), ("val", val)):
                check(f"linear probe on {key} ({split})", pts, prc.max_points_per_scan, prc.crop, 1, mc.probe_buckets,
                      "model.probe_buckets or probe.max_points_per_scan")
        if config.job in ("finetune", "panoptic", "zeroshot"):
            check(f"fine-tuning on {key}", big, fc.max_points_per_scan, fc.crop, int(fc.batch_size), mc.buckets,
                  "model.buckets or finetune.max_points_per_scan")
        if config.job == "detection":  # whole scans: a crop would cut boxes
            check(f"detection training on {key}", big, 0, fc.crop, int(fc.batch_size), mc.buckets, "model.buckets")
            val = largest(PreparedSource(root, "val", s.name))
            check(f"detection on {key} (val)", val, 0, fc.crop, 1, mc.probe_buckets, "model.probe_buckets")
