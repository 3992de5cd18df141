"""Pictures of one prepared frame:

    python -m largead_jax.viz.frame_pictures --dataset DIR/data --source synthetic:nuscenes_like \
        --split train --index 0 --kind slic --out DIR/pictures

writes <out>/<item>_<camera>.png (superpixel boundaries + projected points coloured by depth),
<out>/<item>_bev_labels.png (BEV by semantic label), <out>/<item>_bev_boxes.png (the
ground-truth boxes, when the frame has them), <out>/<item>_bev_superpoints.png and, when
temporal segments are prepared, <out>/<item>_temporal_pair.png (frames t, t+n by segment id).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..data.projection import project_frame
from ..data.sources import source_dirname
from ..data.synthetic.classes import PALETTE
from ..prepared.cache import PreparedSource
from ..superpixels.kinds import resize_ids
from ..superpixels.superpoints import superpoints
from .draw import bev, camera_overlay, depth_colours, draw_boxes, id_colours, save_png


def frame_pictures(frame, id_maps, out_dir, classes=None, id_mode="per_image", palette=PALETTE) -> list[Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    item = f"{source_dirname(frame.source)}_{frame.item}"
    projs = project_frame(frame)
    id_maps = [resize_ids(m, cam.hw) for m, cam in zip(id_maps, frame.cameras)]  # stored at the working size
    written = []
    for cam, proj, ids in zip(frame.cameras, projs, id_maps):
        img = camera_overlay(cam.image, ids, proj.pixels, depth_colours(proj.depth))
        written.append(out_dir / f"{item}_{cam.name}.png")
        save_png(written[-1], img)
    if frame.labels is not None:
        lab = palette[np.clip(frame.labels, 0, len(palette) - 1)]
        written.append(out_dir / f"{item}_bev_labels.png")
        save_png(written[-1], bev(frame.points, lab))
    if frame.boxes is not None and len(frame.boxes):  # ground-truth boxes over the scan (grey)
        written.append(out_dir / f"{item}_bev_boxes.png")
        save_png(written[-1], draw_boxes(bev(frame.points, np.full((frame.num_points, 3), 150, np.uint8)), frame.boxes))
    sp = superpoints(frame.num_points, projs, id_maps, classes, id_mode)
    written.append(out_dir / f"{item}_bev_superpoints.png")
    save_png(written[-1], bev(frame.points, id_colours(sp.point_ids)))
    return written


def temporal_pair_picture(src: PreparedSource, anchor: int, out_dir) -> Path | None:
    """Frames t and t+n side by side in BEV, both in frame t's coordinates, coloured by temporal
    segment id (ground / noise grey): a segment keeps its colour across the pair."""
    pair = src.temporal(anchor)
    if pair is None:
        return None
    ids, j, pids = pair
    f0, f1 = src[anchor], src[j]
    rel = np.linalg.inv(f0.pose) @ f1.pose                     # t+n LiDAR -> t LiDAR
    p1 = f1.points.astype(np.float64) @ rel[:3, :3].T + rel[:3, 3]
    ego1 = (rel[0, 3], rel[1, 3], np.arctan2(rel[1, 0], rel[0, 0]))  # frame t+n's sensor, in frame t
    left, right = bev(f0.points, id_colours(ids)), bev(p1, id_colours(pids), ego=ego1)
    gap = np.full((left.shape[0], 8, 3), 255, np.uint8)
    out = Path(out_dir) / f"{source_dirname(f0.source)}_{f0.item}_temporal_pair.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    save_png(out, np.concatenate([left, gap, right], axis=1))
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True, help="prepared dataset folder (WORKDIR/data)")
    p.add_argument("--source", required=True)
    p.add_argument("--split", default="train")
    p.add_argument("--index", type=int, default=0)
    p.add_argument("--kind", default="slic", help="superpixel kind: slic | sam | seem")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    src = PreparedSource(a.dataset, a.split, a.source)
    frame = src[a.index]
    maps, classes = src.superpixels(a.index, a.kind)
    for path in frame_pictures(frame, maps, a.out, classes) + [temporal_pair_picture(src, a.index, a.out)]:
        if path is not None:
            print(path)


if __name__ == "__main__":
    main()
