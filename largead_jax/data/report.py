"""What the prepared data hold: frames, points, superpixels per image and the share of points
that each superpixel kind turns into superpoints (the quantities the contrastive losses see)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..superpixels.superpoints import superpoints
from .cache import PreparedSource
from .projection import project_frame


def data_report(root, config, max_frames: int = 4) -> dict:
    """Per source and superpixel kind: mean superpixels per image, mean superpoints per frame,
    and the fraction of points that land in a superpixel (first `max_frames` train frames)."""
    out = {}
    for src_cfg in config.data.sources.values():
        src = PreparedSource(root, "train", src_cfg.name)
        frames = [src[i] for i in range(min(max_frames, len(src)))]
        entry = {"train_frames": len(src), "mean_points": float(np.mean([f.num_points for f in frames])),
                 "cameras": len(frames[0].cameras), "kinds": {}}
        projs = [project_frame(f) for f in frames]
        for kind in config.data.superpixels:
            per_img, per_frame, covered = [], [], []
            for i, (f, pr) in enumerate(zip(frames, projs)):
                maps, classes = src.superpixels(i, kind)
                per_img += [int(m.max()) + 1 for m in maps]
                sp = superpoints(f.num_points, pr, maps, classes, "per_image")
                per_frame.append(len(np.unique(sp.point_ids[sp.point_ids >= 0])))
                covered.append(float((sp.point_ids >= 0).mean()))
            entry["kinds"][kind] = {"superpixels_per_image": float(np.mean(per_img)),
                                    "superpoints_per_frame": float(np.mean(per_frame)),
                                    "points_in_superpixels": float(np.mean(covered))}
        out[src_cfg.name] = entry
    return out


def print_report(report: dict) -> None:
    print(f"{'source':<26}{'kind':<6}{'sp/image':>10}{'superpoints':>13}{'pts covered':>13}")
    for name, e in report.items():
        for kind, k in e["kinds"].items():
            print(f"{name:<26}{kind:<6}{k['superpixels_per_image']:>10.1f}{k['superpoints_per_frame']:>13.1f}"
                  f"{100 * k['points_in_superpixels']:>12.1f}%")


def write_report(report: dict, path) -> None:
    Path(path).write_text(json.dumps(report, indent=1))
