"""Every data source by name, in one registry: `load_source(name, root, split, **options)` opens
one, `source_kind(name)` says what the code needs to know of its family (generated or on disk,
its label space, its thing classes, how to fix a source that does not open)."""
from __future__ import annotations

import dataclasses
from typing import Callable

KITTI_FORMAT = ("semantickitti", "scribblekitti", "semanticposs", "semanticstf", "synlidar", "rellis3d")
SYNTHETIC = "synthetic:"
_VEHICLE_WORDS = ("car", "truck", "vehicle", "bicycle", "motorcycle", "bus")


def _synthetic_open(name, root, split, options):
    from .synthetic.source import SyntheticSource

    if root is not None:
        raise ValueError(f"{name} is generated and takes no root (got {root!r})")
    return SyntheticSource(name.split(":", 1)[1], split=split, **options)


def _synthetic_classes(name, options):
    from .synthetic import classes as C

    return tuple(C.CLASS_NAMES), tuple(C.VEHICLE_CLASSES), tuple(C.THING_CLASSES)


def _nuscenes_open(name, root, split, options):
    from .readers.nuscenes import NuScenesSource

    return NuScenesSource(root, split=split, **options)


def _nuscenes_classes(name, options):
    from .readers import nuscenes as N

    return N.CLASS_NAMES, N.VEHICLE_CLASSES, N.THING_CLASSES


def _kitti_open(name, root, split, options):
    from .readers.kitti_format import KittiFormatSource

    return KittiFormatSource(root, split=split, name=name, **options)


def _kitti_classes(name, options):
    from .readers import kitti_format as kf

    names, vehicles = kf.CLASS_NAMES, kf.VEHICLE_CLASSES
    if options.get("label_map"):
        names = kf.load_label_map(options["label_map"])["names"]
        if names is None:
            raise ValueError(f"{options['label_map']}: class names need 'labels' and 'learning_map_inv'")
        names = tuple(names)
        vehicles = tuple(i for i, n in enumerate(names) if any(v in n.lower() for v in _VEHICLE_WORDS))
    return names, vehicles, tuple(i for i, n in enumerate(names) if n in kf.THING_NAMES)


def _waymo_open(name, root, split, options):
    from .readers.waymo import WaymoSource

    return WaymoSource(root, split=split, **options)


def _waymo_classes(name, options):
    from .readers import waymo as W

    return W.CLASS_NAMES, W.VEHICLE_CLASSES, W.THING_CLASSES


@dataclasses.dataclass(frozen=True)
class SourceKind:
    family: str                     # "synthetic", "nuscenes", "kitti_format", "waymo"
    on_disk: bool                   # reads a dataset folder (config root) and VFM masks from files
    open: Callable                  # (name, root, split, options) -> sequence of Frames
    classes: Callable               # (name, options) -> (class names, vehicle classes, thing classes)
    hint: str = ""                  # how to fix a source of this family that does not open


_KITTI = SourceKind("kitti_format", True, _kitti_open, _kitti_classes,
                    "options.sequences chooses the sequences of each split (the defaults are SemanticKITTI's)")
REGISTRY = {
    "nuscenes": SourceKind("nuscenes", True, _nuscenes_open, _nuscenes_classes,
                           "options.version names the v1.0-* folder; v1.0-mini's splits are mini_train / mini_val, "
                           "other versions need options.split_file (JSON of scene names per split)"),
    "waymo": SourceKind("waymo", True, _waymo_open, _waymo_classes,
                        "the split is a folder of ROOT (training / validation); check that it holds the component "
                        "folders"),
    **{n: _KITTI for n in KITTI_FORMAT},
}
_SYNTHETIC_KIND = SourceKind("synthetic", False, _synthetic_open, _synthetic_classes)
KNOWN = f"'{SYNTHETIC}<profile>', 'nuscenes', one of {KITTI_FORMAT} or 'waymo'"


def is_synthetic(name: str) -> bool:
    return name.startswith(SYNTHETIC)


def source_kind(name: str) -> SourceKind:
    if is_synthetic(name):
        return _SYNTHETIC_KIND
    if name not in REGISTRY:
        raise ValueError(f"unknown source {name!r}: use {KNOWN}")
    return REGISTRY[name]


def load_source(name: str, root=None, split: str = "train", **options):
    """A sequence (len, indexing) of `Frame`s.

    name: "synthetic:<profile>" (nuscenes_like | kitti_like | waymo_like; needs no root),
        "nuscenes" (options: version, split_file, cameras, lidarseg, panoptic, boxes),
        one of KITTI_FORMAT (options: label_map, sequences, cameras),
        "waymo" (Open Dataset v2 parquet; options: cameras; needs pyarrow).
    options: passed to the source (synthetic: num_scenes, frames_per_scene, seed, cameras).
    A prepared dataset (frames + superpixels on disk) is read with largead_jax.prepared.PreparedSource.
    """
    kind = source_kind(name)
    if kind.on_disk and root is None:
        raise ValueError(f"source {name!r} reads a dataset on disk: set its root (config.data.sources.<key>.root)")
    return kind.open(name, root, split, options)


def source_dirname(name: str) -> str:
    """A source name as a folder / file-name part ("synthetic:kitti_like" -> "synthetic__kitti_like")."""
    return name.replace(":", "__")


def class_info(name: str, options: dict | None = None) -> tuple[tuple, tuple]:
    """(class names with 0 = ignore first, vehicle classes) of a source: the label space that
    evaluation and the incomplete-echo corruption use."""
    return source_kind(name).classes(name, dict(options or {}))[:2]


def thing_classes(name: str, options: dict | None = None) -> tuple:
    """The countable (thing) classes of a source's label space: the classes whose points carry
    instance ids for panoptic segmentation (the others are stuff, instance 0)."""
    return tuple(source_kind(name).classes(name, dict(options or {}))[2])
