"""`load_source(name, root, split, **options)`: one entry point for every data source."""
from __future__ import annotations


def load_source(name: str, root=None, split: str = "train", **options):
    """A sequence (len, indexing) of `Frame`s.

    name: "synthetic:<profile>" (nuscenes_like | kitti_like | waymo_like; needs no root) or
        "prepared" (a folder written by `python -m largead_jax.data.prepare`; root = that folder).
    options: passed to the source (synthetic: num_scenes, frames_per_scene, seed, cameras).
    """
    if name.startswith("synthetic:"):
        from .synthetic.source import SyntheticSource

        if root is not None:
            raise ValueError(f"{name} is generated and takes no root (got {root!r})")
        return SyntheticSource(name.split(":", 1)[1], split=split, **options)
    if name == "prepared":
        from .cache import PreparedSource

        if root is None:
            raise ValueError("the prepared source needs root=<dataset folder>")
        return PreparedSource(root, split=split, **options)
    raise ValueError(f"unknown source {name!r}: use 'synthetic:<profile>' or 'prepared'")
