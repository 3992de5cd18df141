"""`synthetic:<profile>` — the embedded procedural driving scenes as a sequence of Frames.

Frame k of scene s is a pure function of (seed, split, s, k): indexing is random-access and
repeatable, which the cache, the loader and resumed runs rely on.
"""
from __future__ import annotations

import functools
import zlib
from collections.abc import Sequence

import numpy as np

from ..frame import Camera, Frame, item_name
from .profiles import get_profile
from .render import instance_boxes, render, scan
from .scene import make_scene

_SPLIT_SALT = {"train": 0, "val": 1, "test": 2}


class SyntheticSource(Sequence):
    """num_scenes scenes x frames_per_scene frames of one sensor profile.

    Splits use disjoint scene seeds. `cameras=False` skips image rendering (LiDAR-only use,
    e.g. downstream segmentation), which makes frames several times cheaper.
    """

    def __init__(self, profile: str, split: str = "train", num_scenes: int = 4, frames_per_scene: int = 8,
                 seed: int = 0, cameras: bool = True, sweeps: int = 1):
        if split not in _SPLIT_SALT:
            raise ValueError(f"unknown split {split!r}; synthetic sources have {sorted(_SPLIT_SALT)}")
        if num_scenes < 1 or frames_per_scene < 1:
            raise ValueError("num_scenes and frames_per_scene must be >= 1")
        self.profile = get_profile(profile)
        self.name = f"synthetic:{profile}"
        self.split, self.num_scenes, self.frames_per_scene = split, int(num_scenes), int(frames_per_scene)
        self.seed, self.with_cameras = int(seed), bool(cameras)
        if not (isinstance(sweeps, int) and 1 <= sweeps <= 100):
            raise ValueError(f"sweeps={sweeps!r}: an integer in [1, 100]")
        self.sweeps = sweeps   # > 1: each frame with its earlier frames (the embedded stand-in for LiDAR sweeps)

    def __len__(self) -> int:
        return self.num_scenes * self.frames_per_scene

    def scene_seed(self, s: int) -> int:
        ss = np.random.SeedSequence([self.seed, _SPLIT_SALT[self.split], s, zlib.crc32(self.profile.name.encode())])
        return int(ss.generate_state(1)[0])

    @functools.lru_cache(maxsize=4)
    def scene(self, s: int):
        duration = self.frames_per_scene * self.profile.dt
        return make_scene(self.scene_seed(s), duration)

    def sequence_name(self, s: int) -> str:
        return f"{self.split}-{s:04d}"

    def describe(self, i: int) -> str:
        return f"{self.name} {self.split}: frame {self.item_name(i)}"

    def inputs(self, i: int) -> list:
        """No file: a frame is a function of the config (its fingerprint covers it)."""
        return []

    def item_name(self, i: int) -> str:
        """Frame i's prepared item name without generating it (Frame.item)."""
        s, k = divmod(int(i), self.frames_per_scene)
        return item_name(self.sequence_name(s), k)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        i = int(i)
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"{self.name} {self.split}: index {i} out of range ({len(self)} frames)")
        s, k = divmod(i, self.frames_per_scene)
        scene = self.scene(s)
        t = k * self.profile.dt
        rng = np.random.default_rng([self.scene_seed(s), k, 7])
        pts, feats, cls, inst, pose = scan(scene, self.profile, t, rng)
        names = self.profile.feature_names
        if self.sweeps > 1:
            pts, feats, cls, inst = self._with_sweeps(scene, s, k, pose, pts, feats, cls, inst)
            names = names + ("time_lag",)
        cams = []
        if self.with_cameras:
            for spec in self.profile.cameras:
                img, sem, ins, part, K = render(scene, spec, pose, t, rng)
                cams.append(Camera(spec.name, img, K, spec.T_cam_lidar(), semantic=sem, instance=ins, part=part))
        return Frame(points=pts, features=feats, cameras=cams, pose=pose, timestamp=t, source=self.name,
                     labels=cls, instances=inst, sequence=self.sequence_name(s), index=k,
                     feature_names=names, boxes=instance_boxes(scene.prims.at(t), pose, inst))   # sweeps: no ids

    def _with_sweeps(self, scene, s, k, pose, pts, feats, cls, inst):
        """The frame's scan, then the scans of frames k-1, ..., k-sweeps+1 of its scene (each as
        that frame itself draws it) moved into its LiDAR frame, with time_lag = the time between
        them; the earlier scans' points are unlabelled (0), without instance."""
        to_now = np.linalg.inv(pose)
        P, F, C, I_ = [pts], [np.c_[feats, np.zeros(len(pts))]], [cls], [inst]
        for j in range(1, self.sweeps):
            if k - j < 0:
                break
            tj = (k - j) * self.profile.dt
            pj, fj, _, _, posej = scan(scene, self.profile, tj, np.random.default_rng([self.scene_seed(s), k - j, 7]))
            T = to_now @ posej
            P.append((pj.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32))
            F.append(np.c_[fj, np.full(len(pj), k * self.profile.dt - tj)])
            C.append(np.zeros(len(pj), cls.dtype))
            I_.append(np.zeros(len(pj), inst.dtype))
        return np.concatenate(P), np.concatenate(F).astype(np.float32), np.concatenate(C), np.concatenate(I_)
