"""The training batch: what every jitted step reads (pretraining, fine-tuning, probing, detection,
zero-shot distillation). The sparse part (voxels, maps) comes from the sparse layer
(sparse/batch.py); the per-point and per-image fields are the jobs' own, so they live here, with
the batch's builder (train/scans.py)."""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

from ..sparse.batch import SparseInput


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Batch:
    """A training or evaluation batch. Fields a job does not use are None (no leaves)."""

    point_feats: Any            # (P, L + 1) float32 normalised features + occupancy channel (point_features)
    sparse: SparseInput
    labels: Any = None          # (P,) int32 semantic class (downstream training); 0 = ignore, also on padding
    instances: Any = None       # (P,) int32 instance id (panoptic training); 0 = stuff / none
    centre_offset: Any = None   # (P, 2) float32 offset (x, y) of each point to its instance's centre
    # pretraining: S scans of C cameras in a shard, images (H, W)
    images: Any = None          # (S * C, H, W, 3) uint8 camera images fed to the frozen teacher
    pixel_sp: Any = None        # (S * C, H, W) int32 superpixel id of each pixel, -1 = none
    point_sp: Any = None        # (P,) int32 superpoint id of each point (same id space), -1 = none
    point_tmp0: Any = None      # (P,) int32 temporal segment id of the points of frame t of each pair, else -1
    point_tmp1: Any = None      # (P,) int32 the same for frame t+n
    tmp_sample: Any = None      # (S * M,) int32 points whose L_tmp / L_p2s terms are averaged, -1 = none
    point_cls: Any = None       # (P,) int32 VFM class under each point (L_cdp), -1 = none
    point_pix: Any = None       # (P,) int32 flat index of each point's pixel in (S * C * H * W), -1 = unmatched
    ppkt_sample: Any = None     # (S * K,) int32 matched points of PPKT's point-to-pixel loss, -1 = none
    source: Any = None          # (S,) int32 source index of each scan
    # zero-shot distillation (downstream/zeroshot.py)
    point_target: Any = None    # (P, E) float32 the language-aligned 2D teacher's feature at each point
    target_mask: Any = None     # (P,) bool points a camera sees (the others have no target)
    # detection (CenterPoint on a VoxelNet grid batch; downstream/detection_targets.py), B scans, M boxes
    bev_cell: Any = None        # (V_4,) int32 flat (B, D, Y, X) cell of each level-4 voxel, -1 = padding
    det_heatmap: Any = None     # (B, Y, X, K) float32 Gaussian peaks of the K classes (group order)
    det_index: Any = None       # (B, M) int32 flat Y * X centre cell of each box
    det_group: Any = None       # (B, M) int32 class group of each box
    det_mask: Any = None        # (B, M) float32 1 on real boxes
    det_target: Any = None      # (B, M, 10) float32 offset x y, z, log l w h, cos sin yaw, vx vy

    def replace(self, **fields) -> "Batch":
        return dataclasses.replace(self, **fields)


def shard(batch, i: int):
    """Shard i of a batch whose leaves carry a leading shard axis."""
    return jax.tree_util.tree_map(lambda a: a[i], batch)


def stack(batches: list):
    """Batches of equal shapes -> one batch with a leading shard axis (numpy)."""
    return jax.tree_util.tree_map(lambda *xs: np.stack(xs), *batches)
