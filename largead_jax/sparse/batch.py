"""One sparse batch: several scans voxelised together, every capacity padded to a bucket.

The whole set of capacities (points, voxels per level, kernel-map blocks per level) is a pure
function of one bucket size, the level-0 voxel capacity. A batch takes the smallest bucket
whose capacities all hold it, so a run compiles once per bucket used, never once per scan.
Nothing is truncated: a batch that fits no bucket raises CapacityError (crop scans in the loader,
counted, if that is what you want).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .kernel_map import CENTRE, CapacityError, KernelMap, blocks_from_pairs, downsample, submanifold_pairs
from .voxelize import grid_coords, unique_voxels

DEFAULT_BUCKETS = (2048, 4096, 6144, 8192, 12288, 16384, 24576, 32768, 49152, 65536, 98304, 131072, 196608, 262144)
# Capacity of level l relative to level 0, and of the 3x3x3 map in pairs per voxel. Measured on
# the embedded scans (cylindrical 0.1 m): levels shrink 1.7-3x per stride and have 4.5-9.6 pairs
# per voxel; these bounds leave headroom, and a batch beyond them moves up one bucket.
LEVEL_RATIO = (1.0, 0.65, 0.35, 0.17, 0.09, 0.05)
PAIRS_PER_VOXEL = (6, 7, 8, 9, 10, 11)  # centre offset excluded (done densely)
POINTS_PER_VOXEL = 3.0
# point capacities of a bucket: the smallest tier x bucket that holds the points. Cropped scans
# have about one point per voxel, full dense scans up to three; one tier would make every
# per-point op (heads, losses) run on three times the rows cropped batches need.
POINT_TIERS = (1, 2, 3)


def _block_for(pairs: int, offsets: int, max_block: int) -> int:
    """Largest power of two giving each offset about two blocks: big blocks keep the matmul
    efficient, small ones keep per-offset padding low on the coarse levels."""
    b = 1 << max(0, int(np.floor(np.log2(max(pairs / (2 * offsets), 1)))))
    return int(min(max_block, max(64, b)))


@dataclasses.dataclass(frozen=True)
class Capacity:
    bucket: int
    points: int
    voxels: tuple         # per level
    sub_block: tuple      # pairs per block of each level's 3x3x3 map
    sub_blocks: tuple     # blocks of each level's 3x3x3 map
    down_block: tuple     # pairs per block of each l -> l+1 map
    down_blocks: tuple

    @staticmethod
    def for_bucket(bucket: int, levels: int, max_block: int = 2048) -> "Capacity":
        if levels > len(LEVEL_RATIO):
            raise ValueError(f"at most {len(LEVEL_RATIO)} levels")
        vox = tuple(max(64, int(np.ceil(bucket * LEVEL_RATIO[l] / 8)) * 8) for l in range(levels))
        sub_pairs = [v * PAIRS_PER_VOXEL[l] for l, v in enumerate(vox)]
        sub_block = tuple(_block_for(p, 27, max_block) for p in sub_pairs)
        sub = tuple(int(np.ceil(p / b)) + 27 for p, b in zip(sub_pairs, sub_block))
        down_block = tuple(_block_for(v, 8, max_block) for v in vox[:-1])
        down = tuple(int(np.ceil(v / b)) + 8 for v, b in zip(vox[:-1], down_block))
        return Capacity(bucket, int(bucket * POINTS_PER_VOXEL), vox, sub_block, sub, down_block, down)


@dataclasses.dataclass
class SparseBatch:
    """Host arrays of one batch (see `as_dict` for what the model reads)."""

    capacity: Capacity
    coords: list              # per level (V_l, 4) int32 [batch, x, y, z], padded with -1
    voxel_mask: list          # per level (V_l,) bool
    sub: list                 # per level KernelMap (3x3x3 submanifold, centre offset excluded)
    down: list                # per transition l -> l+1 KernelMap (kernel 2, stride 2)
    point_voxel: np.ndarray   # (P,) int32 level-0 voxel of each point; padding -> V_0 (dropped)
    point_mask: np.ndarray    # (P,) bool
    point_batch: np.ndarray   # (P,) int32 scan index, -1 for padding
    num_points: list          # real points per scan
    num_voxels: list          # real voxels per level

    def as_dict(self) -> dict:
        d = {"point_voxel": self.point_voxel, "point_mask": self.point_mask, "point_batch": self.point_batch}
        for l, (m, km) in enumerate(zip(self.voxel_mask, self.sub)):
            d[f"vmask{l}"] = m
            d[f"sub{l}_in"], d[f"sub{l}_out"], d[f"sub{l}_off"] = km.in_idx, km.out_idx, km.offset
        for l, km in enumerate(self.down):
            d[f"down{l}_in"], d[f"down{l}_out"], d[f"down{l}_off"] = km.in_idx, km.out_idx, km.offset
        return d


def _fits(cap: Capacity, npts, nvox, sub_counts, down_counts) -> bool:
    if npts > cap.points or any(n > v for n, v in zip(nvox, cap.voxels)):
        return False
    for l, counts in enumerate(sub_counts):
        if int((-(-counts // cap.sub_block[l])).sum()) > cap.sub_blocks[l]:
            return False
    for l, counts in enumerate(down_counts):
        if int((-(-counts // cap.down_block[l])).sum()) > cap.down_blocks[l]:
            return False
    return True


def point_features(feats: np.ndarray, capacity: int) -> np.ndarray:
    """(capacity, C + 1) float32: the real points' features, then an occupancy channel (1 on
    real points, 0 on padding) that every model input carries."""
    out = np.zeros((capacity, feats.shape[1] + 1), np.float32)
    out[: len(feats), :-1] = feats
    out[: len(feats), -1] = 1.0
    return out


def build_batch(point_sets, levels: int = 5, grid: str = "cylindrical", voxel_size=(0.1, 1.0, 0.1),
                buckets=DEFAULT_BUCKETS, max_block: int = 2048, min_points: int = 0) -> SparseBatch:
    """Voxelise scans (list of (N_b, 3) arrays) into one padded sparse batch. The point capacity
    is the smallest POINT_TIERS multiple of the bucket holding max(points, min_points)."""
    coords0, p2v, pb, offs = [], [], [], 0
    for b, pts in enumerate(point_sets):
        c, inv = unique_voxels(grid_coords(pts, grid, voxel_size))
        coords0.append(np.concatenate([np.full((len(c), 1), b, np.int64), c], axis=1))
        p2v.append(inv + offs)
        pb.append(np.full(len(inv), b, np.int32))
        offs += len(c)
    coords = [np.concatenate(coords0)]
    downs = []
    for _ in range(levels - 1):
        coarse, pairs = downsample(coords[-1])
        downs.append(pairs)
        coords.append(coarse)
    subs = []
    for c in coords:  # the centre offset is done densely by the conv (see submanifold_map)
        i, o, k = submanifold_pairs(c)
        keep = k != CENTRE
        subs.append((i[keep], o[keep], k[keep]))
    npts = int(sum(len(p) for p in point_sets))
    nvox = [len(c) for c in coords]
    sub_counts = [np.bincount(k, minlength=27) for (_, _, k) in subs]
    down_counts = [np.bincount(k, minlength=8) for (_, _, k) in downs]
    cap = None
    for bucket in buckets:
        c = Capacity.for_bucket(bucket, levels, max_block)
        if _fits(c, npts, nvox, sub_counts, down_counts):
            cap = c
            break
    if cap is None:
        raise CapacityError(f"batch of {len(point_sets)} scans ({npts} points, voxels per level {nvox}) exceeds "
                            f"the largest bucket {buckets[-1]}: crop the scans or add a bucket")
    want = max(npts, int(min_points))
    tiers = [t * cap.bucket for t in POINT_TIERS if t * cap.bucket >= want]
    if not tiers:
        raise CapacityError(f"{want} points exceed the point capacity {POINT_TIERS[-1] * cap.bucket} of bucket "
                            f"{cap.bucket}")
    cap = dataclasses.replace(cap, points=tiers[0])
    out_coords, masks, sub_maps, down_maps = [], [], [], []
    for l in range(levels):
        v = cap.voxels[l]
        pad = np.full((v, 4), -1, np.int32)
        pad[: nvox[l]] = coords[l]
        out_coords.append(pad)
        masks.append(np.arange(v) < nvox[l])
        i, o, k = subs[l]
        sub_maps.append(blocks_from_pairs(i, o, k, 27, cap.sub_block[l], v, v, cap.sub_blocks[l]))
    for l in range(levels - 1):
        i, o, k = downs[l]
        down_maps.append(blocks_from_pairs(i, o, k, 8, cap.down_block[l], cap.voxels[l], cap.voxels[l + 1],
                                           cap.down_blocks[l]))
    pv = np.full(cap.points, cap.voxels[0], np.int32)
    pv[:npts] = np.concatenate(p2v)
    pbatch = np.full(cap.points, -1, np.int32)
    pbatch[:npts] = np.concatenate(pb)
    return SparseBatch(cap, out_coords, masks, sub_maps, down_maps, pv, np.arange(cap.points) < npts, pbatch,
                       [len(p) for p in point_sets], nvox)


__all__ = ["Capacity", "SparseBatch", "build_batch", "CapacityError", "KernelMap"]
