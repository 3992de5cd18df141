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
    return c
