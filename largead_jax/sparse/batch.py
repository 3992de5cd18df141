"""One sparse batch: several scans voxelised together, every capacity padded to a bucket.

The whole set of capacities (points, voxels per level, kernel-map blocks per level) is a pure
function of one bucket size, the level-0 voxel capacity. A batch takes the smallest bucket
whose capacities all hold it, so a run compiles once per bucket used, never once per scan.
Nothing is truncated: a batch that fits no bucket raises CapacityError (crop scans in the loader,
counted, if that is what you want).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import numpy as np

from .kernel_map import CENTRE, CapacityError, ConvMap, KernelMap, blocks_from_pairs, downsample, neighbour_table, submanifold_pairs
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
    def planned(bucket: int, level_ratio, sub_pairs, down_pairs, down_offsets, max_block: int = 2048) -> "Capacity":
        """The capacities of a bucket from per-level bounds: voxels of level l = bucket x
        level_ratio[l] (a multiple of 8, at least 64); its 3x3x3 map sub_pairs[l] pairs per voxel;
        the l -> l+1 map down_pairs[l] pairs per level-l voxel over down_offsets[l] kernel
        offsets. Blocks: each offset's pairs padded to whole blocks, one spare block per offset."""
        vox = tuple(max(64, int(np.ceil(bucket * r / 8)) * 8) for r in level_ratio)
        sp = [v * q for v, q in zip(vox, sub_pairs)]
        sub_block = tuple(_block_for(p, 27, max_block) for p in sp)
        sub = tuple(int(np.ceil(p / b)) + 27 for p, b in zip(sp, sub_block))
        dp = [int(v * q) for v, q in zip(vox, down_pairs)]
        down_block = tuple(_block_for(p, k, max_block) for p, k in zip(dp, down_offsets))
        down = tuple(int(np.ceil(p / b)) + k for p, b, k in zip(dp, down_block, down_offsets))
        return Capacity(bucket, int(bucket * POINTS_PER_VOXEL), vox, sub_block, sub, down_block, down)

    @staticmethod
    def for_bucket(bucket: int, levels: int, max_block: int = 2048) -> "Capacity":
        """The MinkUNet's: kernel-2 stride-2 transitions, one pair per fine voxel over 8 offsets."""
        if levels > len(LEVEL_RATIO):
            raise ValueError(f"at most {len(LEVEL_RATIO)} levels")
        return Capacity.planned(bucket, LEVEL_RATIO[:levels], PAIRS_PER_VOXEL[:levels], (1.0,) * (levels - 1),
                                (8,) * (levels - 1), max_block)


# --------------------------------------------------------------------------- the batch contract
# One typed pytree, read by the loader (which fills it), the jitted steps and the models. Host
# batches hold numpy arrays, device batches jax arrays; with data parallelism every leaf gains a
# leading shard axis. P = point capacity, V_l = voxel capacity of level l, nb = blocks of a map.


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SparseInput:
    """The geometry of a batch of voxelised scans: what the sparse network needs besides features."""

    point_voxel: Any   # (P,) int32 level-0 voxel of each point; padding -> V_0 (dropped)
    point_mask: Any    # (P,) bool real points
    point_batch: Any   # (P,) int32 scan index of each point, -1 for padding
    voxel_mask: tuple  # per level l: (V_l,) bool real voxels
    sub: tuple         # per level l: ConvMap of the 3x3x3 submanifold conv (centre offset done densely)
    down: tuple        # per transition l -> l+1: ConvMap of the strided conv (kernel 2 stride 2 for the
                       # MinkUNet; VoxelNet's kernel-3 maps, grid_batch.py), reversed: the transposed conv
    parents: tuple = ()  # VoxelNet only: per transition l -> l+1, (V_l,) int32 row of each voxel's coarse
                         # voxel (the centre-most tap), V_{l+1} for none: per-point features from every stage
    coords: tuple = ()   # model.maps = "device" only: per level (V_l, 4) int32 voxel coordinates (padding -1),
                         # with sub and down empty until device_maps.with_device_maps builds their tables


@dataclasses.dataclass
class SparseBatch:
    """Host arrays of one voxelised batch, with its capacity and counts (`arrays()`: the device part)."""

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
    parents: list = dataclasses.field(default_factory=list)  # VoxelNet grids only (SparseInput.parents)
    outside: int = 0          # points outside a bounded grid's range (no voxel; grid_batch.py)
    maps: str = "host"        # "device": sub and down are empty, the coordinates travel instead

    def arrays(self) -> SparseInput:
        if self.maps == "device":
            return SparseInput(self.point_voxel, self.point_mask, self.point_batch, tuple(self.voxel_mask), (), (),
                               tuple(self.parents), tuple(self.coords))
        return SparseInput(self.point_voxel, self.point_mask, self.point_batch, tuple(self.voxel_mask),
                           tuple(k.conv_map() for k in self.sub), tuple(k.conv_map() for k in self.down),
                           tuple(self.parents))


def _over(cap: Capacity, npts, nvox, sub_counts, down_counts) -> str | None:
    """The first capacity of `cap` the batch exceeds, in words, or None when it fits."""
    if npts > cap.points:
        return f"{npts} points exceed the point capacity {cap.points}"
    for l, (n, v) in enumerate(zip(nvox, cap.voxels)):
        if n > v:
            return f"level {l} has {n} voxels, its capacity is {v}"
    for kind, counts_l, block, blocks in (("3x3x3", sub_counts, cap.sub_block, cap.sub_blocks),
                                          ("strided", down_counts, cap.down_block, cap.down_blocks)):
        for l, counts in enumerate(counts_l):
            need = int((-(-counts // block[l])).sum())
            if need > blocks[l]:
                return f"the {kind} kernel map of level {l} needs {need} blocks of {block[l]} pairs, its capacity is " \
                       f"{blocks[l]}"
    return None


CAPACITY_KEYS = "model.buckets (training), model.probe_buckets (probe and evaluation) or the crops " \
    "pretrain.max_points_per_scan, finetune.max_points_per_scan, probe.max_points_per_scan"


def point_features(feats: np.ndarray, capacity: int) -> np.ndarray:
    """(capacity, C + 1) float32: the real points' features, then an occupancy channel (1 on
    real points, 0 on padding) that every model input carries."""
    out = np.zeros((capacity, feats.shape[1] + 1), np.float32)
    out[: len(feats), :-1] = feats
    out[: len(feats), -1] = 1.0
    return out


def build_batch(point_sets, levels: int = 5, grid: str = "cylindrical", voxel_size=(0.1, 1.0, 0.1),
                buckets=DEFAULT_BUCKETS, max_block: int = 2048, min_points: int = 0,
                keys: str = CAPACITY_KEYS, maps: str = "host") -> SparseBatch:
    """Voxelise scans (list of (N_b, 3) arrays) into one padded sparse batch. The point capacity
    is the smallest POINT_TIERS multiple of the bucket holding max(points, min_points). A batch
    that fits no bucket raises CapacityError naming the limit hit and `keys` (what to change).
    maps "device": no kernel maps here, the coordinates of every level instead (device_maps.py)."""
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
    vox = Voxelised(tuple(len(p) for p in point_sets), p2v, pb, coords, downs, (8,) * (levels - 1))
    return assemble(vox, functools.partial(Capacity.for_bucket, levels=levels, max_block=max_block), buckets,
                    min_points, keys, maps)


@dataclasses.dataclass(frozen=True)
class Voxelised:
    """The voxelised scans of a batch, before padding: what `assemble` packs."""
    scan_points: tuple          # points per scan
    point_voxel: list           # per scan: each point's level-0 voxel in the batch, -1 = dropped (outside the grid)
    point_scan: list            # per scan: the scan index of each point
    coords: list                # per level: (V_l, 4) batch index + voxel coordinates
    downs: list                 # per strided map l -> l+1: (in, out, offset) pairs
    down_offsets: tuple         # per strided map: its number of kernel offsets
    parents: tuple = ()         # per level with one: each voxel's parent at the next level, -1 = none
    outside: int = 0            # points dropped outside the grid (counted, never silent)


def assemble(v: Voxelised, capacity_for, buckets, min_points: int, keys: str, maps: str = "host") -> SparseBatch:
    """The padded SparseBatch of voxelised scans: coords per level, the strided maps and a 3x3x3
    submanifold map on each of the first len(capacity.sub_block) levels, in the smallest bucket
    whose `capacity_for(bucket)` holds them all (CapacityError naming `keys` when none does).
    maps "device": coords only; the bucket then holds the points and voxels (the tables built on
    the device have one row per voxel, no blocks to fit)."""
    if maps not in ("host", "device"):
        raise ValueError(f"maps={maps!r}: 'host' or 'device'")
    if maps == "device" and (v.parents or v.down_offsets and set(v.down_offsets) != {8}):
        raise ValueError("maps='device' builds the MinkUNet's kernel-2 maps only; VoxelNet grids keep host maps")
    coords, downs, down_offsets = v.coords, v.downs, v.down_offsets
    subs, full = [], []
    for c in coords[: len(capacity_for(buckets[0]).sub_block) if maps == "host" else 0]:
        # the blocked maps leave the centre offset to a dense matmul (see submanifold_map)
        i, o, k = submanifold_pairs(c)
        keep = k != CENTRE
        subs.append((i[keep], o[keep], k[keep]))
        full.append((i, o, k))
    npts = int(sum(v.scan_points))
    nvox = [len(c) for c in coords]
    sub_counts = [np.bincount(k, minlength=27) for (_, _, k) in subs]
    down_counts = ([np.bincount(k, minlength=n) for (_, _, k), n in zip(downs, down_offsets)] if maps == "host"
                   else [])
    cap, why = None, None
    for bucket in buckets:
        c = capacity_for(bucket)
        why = _over(c, npts, nvox, sub_counts, down_counts)
        if why is None:
            cap = c
            break
    if cap is None:
        raise CapacityError(f"a batch of {len(v.scan_points)} scans ({npts} points, voxels per level {nvox}) fits no "
                            f"bucket of {tuple(buckets)}: in the largest, {why}; raise or add a bucket, or crop the "
                            f"scans ({keys})")
    want = max(npts, int(min_points))
    tiers = [t * cap.bucket for t in POINT_TIERS if t * cap.bucket >= want]
    if not tiers:
        raise CapacityError(f"{want} points exceed the point capacity {POINT_TIERS[-1] * cap.bucket} of bucket "
                            f"{cap.bucket} ({keys})")
    cap = dataclasses.replace(cap, points=tiers[0])
    levels = len(coords)
    out_coords, masks, sub_maps, down_maps = [], [], [], []
    for l in range(levels):
        nv = cap.voxels[l]
        pad = np.full((nv, 4), -1, np.int32)
        pad[: nvox[l]] = coords[l]
        out_coords.append(pad)
        masks.append(np.arange(nv) < nvox[l])
    for l, ((i, o, k), fl) in enumerate(zip(subs, full)):
        nv = cap.voxels[l]
        km = blocks_from_pairs(i, o, k, 27, cap.sub_block[l], nv, nv, cap.sub_blocks[l])
        sub_maps.append(dataclasses.replace(km, table=neighbour_table(*fl, 27, nv, nv)))
    for l, (i, o, k) in enumerate(downs if maps == "host" else []):
        vi, vo = cap.voxels[l], cap.voxels[l + 1]
        n = down_offsets[l]
        km = blocks_from_pairs(i, o, k, n, cap.down_block[l], vi, vo, cap.down_blocks[l])
        down_maps.append(dataclasses.replace(km, table=neighbour_table(i, o, k, n, vi, vo),
                                             table_t=neighbour_table(o, i, k, n, vo, vi)))
    padded_parents = []
    for l, par in enumerate(v.parents):  # (V_l,) -> padded, padding / none -> the dump row V_{l+1}
        a = np.full(cap.voxels[l], cap.voxels[l + 1], np.int32)
        a[: len(par)] = np.where(par < 0, cap.voxels[l + 1], par)
        padded_parents.append(a)
    pv = np.full(cap.points, cap.voxels[0], np.int32)  # padding and dropped points -> the dump row
    if npts:
        p2v = np.concatenate(v.point_voxel)
        pv[:npts] = np.where(p2v < 0, cap.voxels[0], p2v)
    pbatch = np.full(cap.points, -1, np.int32)
    if npts:
        pbatch[:npts] = np.concatenate(v.point_scan)
    return SparseBatch(cap, out_coords, masks, sub_maps, down_maps, pv, np.arange(cap.points) < npts, pbatch,
                       list(v.scan_points), nvox, padded_parents, v.outside, maps)


__all__ = ["Capacity", "ConvMap", "SparseBatch", "SparseInput", "build_batch", "CapacityError", "KernelMap",
           "point_features"]
