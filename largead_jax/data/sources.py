"""`load_source(name, root, split, **options)`: one entry point for every data source."""
from __future__ import annotations

KITTI_FORMAT = ("semantickitti", "scribblekitti", "semanticposs", "semanticstf", "synlidar", "rellis3d")


def load_source(name: str, root=None, split: str = "train", **options):
    """A sequence (len, indexing) of `Frame`s.

    name: "synthetic:<profile>" (nuscenes_like | kitti_like | waymo_like; needs no root),
        "nuscenes" (options: version, split_file, cameras, lidarseg, panoptic, boxes),
        one of KITTI_FORMAT (options: label_map, sequences, cameras),
        "waymo" (Open Dataset v2 parquet; options: cameras; needs pyarrow).
    options: passed to the source (synthetic: num_scenes, frames_per_scene, seed, cameras).
    A prepared dataset (frames + superpixels on disk) is read with largead_jax.prepared.PreparedSource.
    """
    if name.startswith("synthetic:"):
        from .synthetic.source import SyntheticSource

        if root is not None:
            raise ValueError(f"{name} is generated and takes no root (got {root!r})")
        return SyntheticSource(name.split(":", 1)[1], split=split, **options)
    if name not in ("nuscenes", "waymo") + KITTI_FORMAT:
        raise ValueError(f"unknown source {name!r}: use 'synthetic:<profile>', 'nuscenes', one of {KITTI_FORMAT} "
                         "or 'waymo'")
    if root is None:
        raise ValueError(f"source {name!r} reads a dataset on disk: set its root (config.data.sources.<key>.root)")
    if name == "nuscenes":
        from .readers.nuscenes import NuScenesSource

        return NuScenesSource(root, split=split, **options)
    if name in KITTI_FORMAT:
        from .readers.kitti_format import KittiFormatSource

        return KittiFormatSource(root, split=split, name=name, **options)
    from .readers.waymo import WaymoSource

    return WaymoSource(root, split=split, **options)


def source_dirname(name: str) -> str:
    """A source name as a folder / file-name part ("synthetic:kitti_like" -> "synthetic__kitti_like")."""
    return name.replace(":", "__")


def class_info(name: str, options: dict | None = None) -> tuple[tuple, tuple]:
    """(class names with 0 = ignore first, vehicle classes) of a source: the label space that
    evaluation and the incomplete-echo corruption use."""
    options = dict(options or {})
    if name.startswith("synthetic:"):
        from .synthetic.classes import CLASS_NAMES, VEHICLE_CLASSES

        return tuple(CLASS_NAMES), tuple(VEHICLE_CLASSES)
    if name == "nuscenes":
        from .readers import nuscenes

        return nuscenes.CLASS_NAMES, nuscenes.VEHICLE_CLASSES
    if name in KITTI_FORMAT:
        from .readers import kitti_format as kf

        if options.get("label_map"):
            names = kf.load_label_map(options["label_map"])["names"]
            if names is None:
                raise ValueError(f"{options['label_map']}: class names need 'labels' and 'learning_map_inv'")
            vehicles = tuple(i for i, n in enumerate(names) if any(v in n.lower() for v in ("car", "truck", "vehicle",
                                                                                            "bicycle", "motorcycle", "bus")))
            return tuple(names), vehicles
        return kf.CLASS_NAMES, kf.VEHICLE_CLASSES
    if name == "waymo":
        from .readers import waymo

        return waymo.CLASS_NAMES, waymo.VEHICLE_CLASSES
    raise ValueError(f"no class list for source {name!r}")


def thing_classes(name: str, options: dict | None = None) -> tuple:
    """The countable (thing) classes of a source's label space: the classes whose points carry
    instance ids for panoptic segmentation (the others are stuff, instance 0)."""
    if name.startswith("synthetic:"):
        from .synthetic.classes import THING_CLASSES

        return tuple(THING_CLASSES)
    if name == "nuscenes":
        from .readers import nuscenes

        return nuscenes.THING_CLASSES
    if name in KITTI_FORMAT:
        from .readers import kitti_format as kf

        names = class_info(name, options)[0]
        return tuple(i for i, n in enumerate(names) if n in kf.THING_NAMES)
    if name == "waymo":
        from .readers import waymo

        return waymo.THING_CLASSES
    raise ValueError(f"no class list for source {name!r}")
