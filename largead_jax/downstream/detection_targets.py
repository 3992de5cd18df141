"""CenterPoint's targets and decoding on the bird's-eye-view grid of the VoxelNet's level 4.

Targets (host, numpy), as OpenPCDet's CenterHead assigns them: each box of class c draws a
Gaussian peak on its group's heatmap at its centre cell, radius CornerNet's `gaussian_radius` of
the box's length x width in cells (min overlap 0.1, at least 2 cells); the regression target
at the centre's cell is the sub-cell offset, z, log of the length / width / height, cos and sin
of the yaw and the velocity. Boxes whose centre falls outside the grid are left out.

Decoding (jit-able): sigmoid of each group's heatmap, peaks kept where a 3x3 max-pool leaves
them unchanged, the top `k` peaks of each group, boxes read from the group's regression there.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..models.centerpoint import REG_DIMS
from ..sparse.grid_batch import level_shapes

STRIDE = 8   # the level-4 cells are 8 input voxels wide in x and y


@dataclasses.dataclass(frozen=True)
class BevGrid:
    depth: int        # D: level-4 cells in z (2 on nuScenes' range)
    ny: int
    nx: int
    x0: float
    y0: float
    cell_x: float     # metres
    cell_y: float

    @staticmethod
    def of(model_cfg) -> "BevGrid":
        pr, vs = tuple(model_cfg.point_range), tuple(model_cfg.voxel_size)
        d, ny, nx = level_shapes(pr, vs)[-1]
        return BevGrid(d, ny, nx, float(pr[0]), float(pr[1]), vs[0] * STRIDE, vs[1] * STRIDE)


def bev_cells(sb, grid: BevGrid) -> np.ndarray:
    """(V_4,) int32 flat (B, D, Y, X) index of each level-4 voxel of a grid batch, -1 for padding."""
    c = sb.coords[4].astype(np.int64)
    cell = ((c[:, 0] * grid.depth + c[:, 1]) * grid.ny + c[:, 2]) * grid.nx + c[:, 3]
    return np.where(sb.voxel_mask[4], cell, -1).astype(np.int32)


def gaussian_radius(length, width, min_overlap: float = 0.1) -> float:
    """CornerNet's radius (in cells) within which a corner shift keeps IoU >= min_overlap: the
    smallest root of its three cases, as CenterPoint uses it for the heatmap peaks."""
    h, w = float(length), float(width)
    b1, c1 = h + w, w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + np.sqrt(b1 ** 2 - 4 * c1)) / 2
    b2, c2 = 2 * (h + w), (1 - min_overlap) * w * h
    r2 = (b2 + np.sqrt(b2 ** 2 - 16 * c2)) / 2
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * (h + w), (min_overlap - 1) * w * h
    r3 = (b3 + np.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
    return float(min(r1, r2, r3))


def draw_gaussian(heatmap, cx: int, cy: int, radius: int):
    """heatmap (Y, X) = max(heatmap, a 2r+1 Gaussian of sigma (2r + 1) / 6 peaked at (cx, cy))."""
    sigma = (2 * radius + 1) / 6
    ys, xs = np.ogrid[-radius:radius + 1, -radius:radius + 1]
    g = np.exp(-(xs * xs + ys * ys) / (2 * sigma * sigma))
    ny, nx = heatmap.shape
    x0, x1, y0, y1 = max(0, cx - radius), min(nx, cx + radius + 1), max(0, cy - radius), min(ny, cy + radius + 1)
    sub = g[y0 - cy + radius:y1 - cy + radius, x0 - cx + radius:x1 - cx + radius]
    np.maximum(heatmap[y0:y1, x0:x1], sub, out=heatmap[y0:y1, x0:x1])


def assign_targets(boxes_per_scan, cls_per_scan, grid: BevGrid, num_classes: int, group_of, max_objects: int,
                   min_radius: int = 2, min_overlap: float = 0.1) -> tuple[dict, int]:
    """(batch fields of CenterPoint's targets, boxes left out). boxes_per_scan: Boxes (LiDAR
    frame, after augmentation); cls_per_scan: each box's detection class 0..num_classes-1
    (heatmap channel, in group order) or -1 (not detected); group_of: (num_classes,) group of
    each class. A scan with more than `max_objects` boxes in the grid keeps its first ones, as
    OpenPCDet's NUM_MAX_OBJS does; the rest draw no peak and no target, and are counted."""
    b = len(boxes_per_scan)
    hm = np.zeros((b, grid.ny, grid.nx, num_classes), np.float32)
    index = np.zeros((b, max_objects), np.int32)
    group = np.zeros((b, max_objects), np.int32)
    mask = np.zeros((b, max_objects), np.float32)
    target = np.zeros((b, max_objects, REG_DIMS), np.float32)
    dropped = 0
    for s, (bx, cls) in enumerate(zip(boxes_per_scan, cls_per_scan)):
        n = 0
        for j in range(len(bx)):
            if cls[j] < 0:
                continue
            fx = (bx.center[j, 0] - grid.x0) / grid.cell_x
            fy = (bx.center[j, 1] - grid.y0) / grid.cell_y
            cx, cy = int(np.floor(fx)), int(np.floor(fy))
            if not (0 <= cx < grid.nx and 0 <= cy < grid.ny):
                continue
            if n >= max_objects:
                dropped += 1
                continue
            w, length, h = bx.size[j]
            r = max(min_radius, int(gaussian_radius(length / grid.cell_x, w / grid.cell_y, min_overlap)))
            draw_gaussian(hm[s, :, :, cls[j]], cx, cy, r)
            v = bx.velocity[j]
            target[s, n] = [fx - cx, fy - cy, bx.center[j, 2], np.log(length), np.log(w), np.log(h),
                            np.cos(bx.yaw[j]), np.sin(bx.yaw[j]), *np.where(np.isfinite(v), v, 0.0)]
            index[s, n], group[s, n], mask[s, n] = cy * grid.nx + cx, group_of[cls[j]], 1.0
            n += 1
    return dict(det_heatmap=hm, det_index=index, det_group=group, det_mask=mask, det_target=target), dropped


def decode(heatmaps, regs, grid: BevGrid, k: int = 100):
    """Per group g: (scores (B, k), class channel within the group (B, k), boxes (B, k, 9) as
    x, y, z, w, l, h, yaw, vx, vy). Jit-able."""
    out = []
    for h, r in zip(heatmaps, regs):
        b, ny, nx, c = h.shape
        p = jax.nn.sigmoid(h)
        peak = jax.lax.reduce_window(p, -jnp.inf, jax.lax.max, (1, 3, 3, 1), (1, 1, 1, 1), "SAME")
        p = jnp.where(p == peak, p, 0.0)
        scores, flat = jax.lax.top_k(p.reshape(b, ny * nx * c), min(k, ny * nx * c))
        cell, cls = flat // c, flat % c
        reg = jnp.take_along_axis(r.reshape(b, ny * nx, REG_DIMS), cell[..., None], axis=1)
        cy, cx = cell // nx, cell % nx
        x = (cx + reg[..., 0]) * grid.cell_x + grid.x0
        y = (cy + reg[..., 1]) * grid.cell_y + grid.y0
        size = jnp.exp(jnp.clip(reg[..., 3:6], -5.0, 5.0))                  # l, w, h
        yaw = jnp.arctan2(reg[..., 7], reg[..., 6])
        boxes = jnp.stack([x, y, reg[..., 2], size[..., 1], size[..., 0], size[..., 2], yaw, reg[..., 8], reg[..., 9]],
                          axis=-1)
        out.append((scores, cls, boxes))
    return out
