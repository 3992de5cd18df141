"""What the prepared data hold, per source and superpixel kind: superpixels per image, superpoints
per frame, the share of points that land in a superpixel, the superpoints' purity against the
points' true classes, and how many teacher feature cells a superpixel covers at the pretraining
image size (what the contrastive losses actually see)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..data.projection import project_frame
from ..superpixels.kinds import resize_ids
from ..superpixels.superpoints import superpoints
from .cache import PreparedSource, read_temporal_record


def purity(point_ids: np.ndarray, labels: np.ndarray) -> float:
    """Share of the matched points whose true class is the majority class of their superpoint
    (point-weighted; ignore-labelled points left out); NaN when no point is matched."""
    ok = (point_ids >= 0) & (labels > 0)
    if not ok.any():
        return float("nan")
    ids, lab = point_ids[ok].astype(np.int64), labels[ok].astype(np.int64)
    counts = np.zeros((ids.max() + 1, lab.max() + 1), np.int64)
    np.add.at(counts, (ids, lab), 1)
    return float(counts.max(1).sum() / ok.sum())


def data_report(root, config, max_frames: int = 4, teacher_stride: int | None = None) -> dict:
    """Per source and superpixel kind (first `max_frames` train frames). teacher_stride: the
    frozen teacher's output stride, for the teacher cells per superpixel."""
    out = {}
    H, W = (int(v) for v in config.pretrain.image_hw)
    for src_cfg in config.data.sources.values():
        src = PreparedSource(root, "train", src_cfg.name)
        frames = [src[i] for i in range(min(max_frames, len(src)))]
        entry = {"train_frames": len(src), "mean_points": float(np.mean([f.num_points for f in frames])),
                 "cameras": len(frames[0].cameras), "kinds": {}}
        projs = [project_frame(f) for f in frames]
        for kind in config.data.superpixel_kinds:
            per_img, per_frame, covered, pure, cells = [], [], [], [], []
            for i, (f, pr) in enumerate(zip(frames, projs)):
                maps, classes = src.superpixels(i, kind)
                maps = [resize_ids(m, c.hw) for m, c in zip(maps, f.cameras)]  # from the working resolution
                for m in maps:
                    n = int(m.max()) + 1 if (m >= 0).any() else 0
                    per_img.append(n)
                    if n and teacher_stride:  # mean superpixel area at the pretraining size, in teacher cells
                        cells.append((m >= 0).sum() / n * (H * W) / m.size / teacher_stride ** 2)
                sp = superpoints(f.num_points, pr, maps, classes, "per_image")
                per_frame.append(len(np.unique(sp.point_ids[sp.point_ids >= 0])))
                covered.append(float((sp.point_ids >= 0).mean()))
                if f.labels is not None:
                    pure.append(purity(sp.point_ids, f.labels))
            k = {"superpixels_per_image": float(np.mean(per_img)), "superpixels_per_image_range": [min(per_img),
                                                                                                   max(per_img)],
                 "superpoints_per_frame": float(np.mean(per_frame)), "points_in_superpixels": float(np.mean(covered)),
                 "superpoint_purity": float(np.nanmean(pure)) if pure else None}
            if cells:
                k["teacher_cells_per_superpixel"] = float(np.mean(cells))
            entry["kinds"][kind] = k
        entry["prepare_seconds"] = prepare_seconds(root, src_cfg.name)
        out[src_cfg.name] = entry
    return out


def prepare_seconds(root, name: str) -> dict:
    """Per split: each prepare stage's total seconds over the items and its mean per item
    (read, superpixels.<kind>, statistics, write from the done records; temporal_segments per
    pair from the temporal records). Items prepared before timings were kept are not counted."""
    out = {}
    for split in ("train", "val"):
        src = PreparedSource(root, split, name)
        totals, counts = {}, {}
        recs = [src.record(i).get("seconds") for i in range(len(src))]
        recs += [{"temporal_segments": r["seconds"]} for r in (read_temporal_record(src.dir, it) for it in src.items)
                 if r is not None and r.get("seconds") is not None]
        for rec in filter(None, recs):
            for stage, t in rec.items():
                totals[stage] = totals.get(stage, 0.0) + float(t)
                counts[stage] = counts.get(stage, 0) + 1
        out[split] = {st: {"total": totals[st], "per_item": totals[st] / counts[st], "items": counts[st]}
                      for st in sorted(totals)}
    return out


def print_report(report: dict) -> None:
    print(f"{'source':<26}{'kind':<6}{'sp/image':>10}{'(min-max)':>11}{'superpoints':>13}{'pts covered':>13}"
          f"{'purity':>8}{'cells/sp':>10}")
    for name, e in report.items():
        for kind, k in e["kinds"].items():
            lo, hi = k["superpixels_per_image_range"]
            pur = f"{100 * k['superpoint_purity']:.1f}%" if k["superpoint_purity"] is not None else "-"
            cells = f"{k['teacher_cells_per_superpixel']:.1f}" if "teacher_cells_per_superpixel" in k else "-"
            print(f"{name:<26}{kind:<6}{k['superpixels_per_image']:>10.1f}{f'({lo}-{hi})':>11}"
                  f"{k['superpoints_per_frame']:>13.1f}{100 * k['points_in_superpixels']:>12.1f}%{pur:>8}{cells:>10}")
    print_prepare_seconds(report)


def print_prepare_seconds(report: dict) -> None:
    """The per-stage prepare times of the report, one line per source and split."""
    for name, e in report.items():
        for split, stages in e.get("prepare_seconds", {}).items():
            if stages:
                parts = ", ".join(f"{st} {v['per_item']:.3f}" for st, v in stages.items())
                total = sum(v["total"] for v in stages.values())
                print(f"prepare {name}/{split}: {total:.1f} s in all; per item (s): {parts}")


def write_report(report: dict, path) -> None:
    Path(path).write_text(json.dumps(report, indent=1))
