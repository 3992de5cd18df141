"""The host loader of pretraining: prepared frames -> padded, static-shape `Batch`es.

Per scan: per-source feature normalisation (Eq. 11, statistics from the preparation step),
camera sampling, image / superpixel resizing (intrinsics rescaled), superpoints from the
point-pixel matches of the original points (superpixels/superpoints.py, so LiDAR augmentation
never breaks a pair), then augmentation and cropping of the points the network sees
(augment.py). Per batch: voxelisation and kernel maps, padding to static capacities (scans.py).

A batch is a pure function of (seed, step): the sources of its scans and their indices are drawn
from a generator seeded with both, so a resumed run sees exactly the batches it would have seen.
`prefetch()` builds batches in a background thread, off the train step's critical path.
"""
from __future__ import annotations

import dataclasses
import logging
import zlib

import cv2
import numpy as np

from ..common.prefetch import threaded
from ..data.projection import Projection, perturbed_cameras, project_points, scaled_intrinsics
from ..prepared.cache import PreparedSource
from ..prepared.feature_stats import FeatureNorm
from .batch import stack
from ..superpixels.kinds import resize_ids
from ..superpixels.superpoints import superpoints
from .augment import REGION_CROPS, augment_from_config, crop
from .shapes import batch_shape_problems
from .objective import Objective
from .scans import collate, resolved_maps

log = logging.getLogger(__name__)


@dataclasses.dataclass
class SourceEntry:
    key: str
    data: PreparedSource
    share: float
    norm: FeatureNorm
    anchors: list = dataclasses.field(default_factory=list)  # items with a temporal partner


def resize_camera(image, ids, K, hw):
    """Image (area), superpixel ids (nearest) and intrinsics rescaled to hw = (H, W)."""
    h, w = hw
    img = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    return img, resize_ids(ids, hw), scaled_intrinsics(K, image.shape[:2], hw)


class PretrainLoader:
    """Batches for the pretraining step; see the module docstring."""

    def __init__(self, config, dataset_root):
        self.config, self.root = config, dataset_root
        pc, mc = config.pretrain, config.model
        self.cfg, self.model_cfg = pc, mc
        self.seed = int(config.seed)
        self.objective = Objective.from_config(config)
        self.sources = []
        for key, sc in sorted(config.data.sources.items()):
            data = PreparedSource(dataset_root, "train", sc.name)
            norm = FeatureNorm.from_stats(data.stats(), mc.in_features, sc.name)
            self.sources.append(SourceEntry(key, data, float(sc.share), norm))
        problems = batch_shape_problems(config)
        if problems:
            raise ValueError("pretraining batch: " + "; ".join(problems))
        shares = np.array([s.share for s in self.sources])
        self.shares = shares / shares.sum()
        self.smax = int(pc.max_superpixels_per_image)
        self.cams = int(pc.cameras_per_scan)
        self.hw = tuple(pc.image_hw)
        self.shards = int(pc.num_shards)
        self.temporal = self.objective.temporal            # temporal ids and their sample
        self.pairs = self.temporal or bool(pc.temporal_pairs)  # scans drawn as pairs (t, t+n)
        self.tmax = int(pc.max_temporal_segments)
        self.tmp_points = int(pc.temporal_points_per_scan)
        self.ppkt = int(config.loss.ppkt.points_per_scan) if "ppkt" in self.objective.terms else 0
        if self.pairs:
            for s in self.sources:
                s.anchors = s.data.temporal_anchors()
                if not s.anchors:
                    raise ValueError(f"{s.data.dir}: no temporal segments prepared, but loss.tmp / loss.p2s or "
                                     "pretrain.temporal_pairs are on (enable config.data.temporal and run prepare)")
        if pc.mixing == "fixed":
            draws = int(pc.batch_size) // (2 if self.pairs else 1)
            self.fixed = [int(round(sh * draws)) for sh in self.shares]
        self.cdp_kind = config.loss.cdp.class_kind if "cdp" in self.objective.terms else None
        self.num_classes = self.objective.classes

    # ------------------------------------------------------------------ random streams
    def _stream(self, step: int, key: str, draw: int, *purpose: int) -> np.random.Generator:
        """The generator of one draw of a source in a step: draw j of source `key` at `step` uses
        the same numbers in every config of one seed, whatever the row's superpixels, losses or
        other sources, so rows of a table see the same scans, cameras, crops and augmentation."""
        return np.random.default_rng([self.seed, int(step), 12, zlib.crc32(key.encode()), int(draw), *purpose])

    def _cameras(self, frames, rng) -> list[str]:
        """Names of the cameras a draw uses: the same cameras in every frame of a pair."""
        names = [c.name for c in frames[0].cameras if all(any(o.name == c.name for o in f.cameras) for f in frames[1:])]
        if not names:
            return []
        pick = rng.choice(len(names), size=min(self.cams, len(names)), replace=False)
        return [names[i] for i in pick]

    def _crop_centre(self, frame, cam_names, rng):
        """The crop's centre, in the world frame (one place for both frames of a pair): for the
        spatial crop a point that a chosen camera sees (whatever the superpixels cover), for the
        outer crop frame t's sensor; None if the scans are thinned or not cropped."""
        cap = int(self.cfg.max_points_per_scan)
        if self.cfg.crop not in REGION_CROPS or not cap:
            return None
        if self.cfg.crop == "outer":
            return np.asarray(frame.pose, np.float64)[:3, 3].copy()
        seen = [project_points(frame.points, c.K, c.T_cam_lidar, c.hw)[0] for c in map(frame.camera, cam_names)]
        pool = np.unique(np.concatenate(seen)) if seen else np.zeros(0, np.int64)
        p = frame.points[pool[rng.integers(len(pool))] if len(pool) else rng.integers(frame.num_points), :3]
        return np.asarray(frame.pose, np.float64)[:3, :3] @ p.astype(np.float64) + np.asarray(frame.pose)[:3, 3]

    # ------------------------------------------------------------------ one scan
    def _scan(self, entry: SourceEntry, index: int, frame, slot: int, cam_names, centre, draw, tmp_ids=None,
              tmp_slot: int = 0) -> dict:
        """One scan's arrays. cam_names / centre (world frame): the draw's cameras and crop
        centre; draw(purpose): this frame's random streams (0 extrinsic noise, 1 image flips,
        2 augmentation and crop). tmp_ids: its temporal segment ids (pair partners share
        tmp_slot, so one segment has one id in both frames of the pair)."""
        pc = self.cfg
        maps, classes = entry.data.superpixels(index, pc.superpixel_kind)
        if pc.id_mode == "per_class" and classes is None:
            raise ValueError(f"id_mode per_class needs superpixels with classes, '{pc.superpixel_kind}' has none")
        chosen, resized, projs = self._views(frame, maps, cam_names, draw)
        sps = superpoints(frame.num_points, projs, [ids for _, ids, _ in resized],
                          [classes[ci] for ci in chosen] if classes is not None else None, pc.id_mode, self.smax)
        base = slot * self.cams * self.smax  # this scan's slot in the shard's superpixel id space
        point_ids = np.where(sps.point_ids >= 0, sps.point_ids + base, -1).astype(np.int32)
        point_cls = self._point_classes(entry, index, frame, chosen, projs)
        images, pix_ids, point_pix = self._images(frame, slot, base, resized, sps.pixel_ids, projs, draw(1))
        tmp, tmp_dropped = self._temporal_ids(entry, index, frame, tmp_ids, tmp_slot)
        rng = draw(2)
        pts = augment_from_config(frame.points, rng, pc.augment)
        local = None
        if centre is not None:  # the world centre in this frame's LiDAR coordinates (before augmentation)
            pose = np.asarray(frame.pose, np.float64)
            local = pose[:3, :3].T @ (centre - pose[:3, 3])
        per_point, cropped = crop(dict(points=pts, feats=entry.norm(frame.features).astype(np.float32), sp=point_ids,
                                       tmp=tmp, cls=point_cls, pix=point_pix), int(pc.max_points_per_scan), rng, pc.crop,
                                  points=frame.points, centre=None if local is None else local[:2])
        return dict(per_point, images=images, pix_ids=pix_ids, dropped=sps.dropped, cropped=cropped,
                    tmp_dropped=tmp_dropped)

    def _views(self, frame, maps, cam_names, draw):
        """The chosen cameras (indices), each resized with its superpixels and intrinsics to the
        training size, and the points' projection into each (extrinsics perturbed when
        pretrain.misalignment_percent: the Table "sensors" study)."""
        cams = frame.cameras
        if self.cfg.misalignment_percent:
            cams = perturbed_cameras(frame, float(self.cfg.misalignment_percent), draw(0))
        names = [c.name for c in cams]
        chosen = [names.index(n) for n in cam_names]
        resized = [resize_camera(cams[ci].image, maps[ci], cams[ci].K, self.hw) for ci in chosen]
        projs = [Projection(cams[ci].name, *project_points(frame.points, K, cams[ci].T_cam_lidar, self.hw))
                 for ci, (_, _, K) in zip(chosen, resized)]
        return chosen, resized, projs

    def _point_classes(self, entry, index, frame, chosen, projs) -> np.ndarray:
        """(N,) the VFM class under each matched point for L_cdp, -1 where none (or L_cdp off)."""
        point_cls = np.full(frame.num_points, -1, np.int32)
        if self.cdp_kind is None:
            return point_cls
        cls_maps, cls_of = entry.data.superpixels(index, self.cdp_kind)
        if cls_of is None:
            raise ValueError(f"loss.cdp.class_kind '{self.cdp_kind}' has no classes (use a VFM kind such as 'seem')")
        cs = superpoints(frame.num_points, projs, [resize_ids(cls_maps[ci], self.hw) for ci in chosen],
                         [cls_of[ci] for ci in chosen], "per_class", self.num_classes)
        if cs.dropped:
            raise ValueError(f"{entry.data.dir}: item {index} has VFM classes >= loss.cdp.num_classes "
                             f"{self.num_classes}")
        return cs.point_ids

    def _images(self, frame, slot, base, resized, pixel_ids, projs, flips):
        """The scan's camera images and superpixel ids in the shard's id space, flipped together
        (pretrain.augment.image_flip), and each point's pixel in the shard's flat pixel array
        for PPKT (the first camera that sees it; -1 where none or PPKT off)."""
        H, W = self.hw
        images = np.zeros((self.cams, H, W, 3), np.uint8)
        pix_ids = np.full((self.cams, H, W), -1, np.int32)
        point_pix = np.full(frame.num_points, -1, np.int32)
        for c, ((img, _, _), ids, pr) in enumerate(zip(resized, pixel_ids, projs)):
            gids = np.where(ids >= 0, ids + base, -1)
            col = pr.pixels[:, 1]
            if self.cfg.augment.image_flip and flips.random() < 0.5:
                img, gids, col = img[:, ::-1], gids[:, ::-1], W - 1 - col  # image, superpixels, pixels mirror together
            images[c], pix_ids[c] = img, gids
            if self.ppkt:
                free = point_pix[pr.point_idx] < 0
                flat = (((slot * self.cams + c) * H + pr.pixels[:, 0]) * W + col).astype(np.int32)
                point_pix[pr.point_idx[free]] = flat[free]
        return images, pix_ids, point_pix

    def _temporal_ids(self, entry, index, frame, tmp_ids, tmp_slot) -> tuple[np.ndarray, int]:
        """((N,) temporal segment ids in the shard's space, -1 = none; segments beyond
        pretrain.max_temporal_segments, dropped and counted)."""
        tmp = np.full(frame.num_points, -1, np.int32)
        if tmp_ids is None:
            return tmp, 0
        if len(tmp_ids) != frame.num_points:
            raise ValueError(f"{entry.data.dir}: temporal ids of item {index} have {len(tmp_ids)} rows for "
                             f"{frame.num_points} points (stale cache: re-run prepare)")
        t = np.asarray(tmp_ids, np.int32)
        over = t >= self.tmax
        dropped = len(np.unique(t[over])) if over.any() else 0
        return np.where((t >= 0) & ~over, t + tmp_slot * self.tmax, -1).astype(np.int32), dropped

    def draw(self, step: int, entry: SourceEntry, j: int):
        """Draw j of a source at `step`: (items, their temporal ids or Nones, frames, camera names,
        world crop centre); a pair (t, t+n) when scans come in pairs."""
        pick = self._stream(step, entry.key, j)
        if self.pairs:
            anchor = entry.anchors[int(pick.integers(len(entry.anchors)))]
            ids, partner, pids = entry.data.temporal(anchor)
            items, tmp = [anchor, partner], [ids, pids]
        else:
            items, tmp = [int(pick.integers(len(entry.data)))], [None]
        frames = [entry.data[i] for i in items]
        cam_names = self._cameras(frames, pick)
        return items, tmp, frames, cam_names, self._crop_centre(frames[0], cam_names, pick)

    # ------------------------------------------------------------------ one batch
    def batch(self, step: int):
        """(Batch, host stats) of `step`: config.pretrain.num_shards sub-batches stacked on a
        leading axis (one per data-parallel shard), each with the same static capacities. With
        temporal losses on, scans come in pairs (t, t+n) of one source: slots 2k and 2k+1, one
        set of cameras and one crop region (in the world frame) for both."""
        pc = self.cfg
        rng = np.random.default_rng([self.seed, int(step), 11])  # the sources of the draws only
        B = int(pc.batch_size)
        draws = B // 2 if self.pairs else B
        if pc.mixing == "per_batch":
            src = [int(rng.choice(len(self.sources), p=self.shares))] * draws
        elif pc.mixing == "mixed":
            src = [int(s) for s in rng.choice(len(self.sources), size=draws, p=self.shares)]
        elif pc.mixing == "fixed":
            src = [k for k, n in enumerate(self.fixed) for _ in range(n)]
        else:
            raise ValueError(f"unknown mixing {pc.mixing!r}: 'mixed', 'per_batch' or 'fixed'")
        per = B // self.shards
        scans, scan_src, shared, seen = [], [], [], {}
        for d, s in enumerate(src):
            entry = self.sources[s]
            j = seen[s] = seen.get(s, -1) + 1  # the j-th draw of this source in this step
            items, prepared, frames, cam_names, centre = self.draw(step, entry, j)
            tmp = prepared if self.temporal else [None] * len(items)
            slot = (len(items) * d) % per
            for k, (item, frame, t) in enumerate(zip(items, frames, tmp)):
                def draw(purpose, k=k):
                    return self._stream(step, entry.key, j, k + 1, purpose)

                scans.append(self._scan(entry, item, frame, slot + k, cam_names, centre, draw, t, slot // 2))
                scan_src.append(s)
            if self.temporal:
                shared.append(_shared_segments(*prepared, scans[-2]["tmp"], scans[-1]["tmp"]))
        groups = [scans[i * per:(i + 1) * per] for i in range(self.shards)]
        buckets = tuple(self.model_cfg.buckets)
        built = [self._collate(g, buckets) for g in groups]
        top = max(sb.capacity.bucket for sb, _ in built)  # one capacity for every shard
        top_pts = max(sb.capacity.points for sb, _ in built if sb.capacity.bucket == top)
        built = [(sb, b) if (sb.capacity.bucket, sb.capacity.points) == (top, top_pts) else
                 self._collate(g, (top,), top_pts) for (sb, b), g in zip(built, groups)]
        parts = []
        for i, ((sb, b), g) in enumerate(zip(built, groups)):
            extra = dict(images=np.concatenate([s["images"] for s in g]), pixel_sp=np.concatenate([s["pix_ids"] for s in g]),
                         source=np.array(scan_src[i * per:(i + 1) * per], np.int32))
            sample_rng = np.random.default_rng([self.seed, int(step), 13, i])
            if self.temporal:
                extra["tmp_sample"] = self._sample(g, "tmp", self.tmp_points, sample_rng)
            if self.ppkt:
                extra["ppkt_sample"] = self._sample(g, "pix", self.ppkt, sample_rng)
            parts.append(b.replace(**extra))
        stats = {"bucket": top, "points": sum(len(s["points"]) for s in scans),
                 "dropped_superpixels": sum(s["dropped"] for s in scans),
                 "dropped_temporal_segments": sum(s["tmp_dropped"] for s in scans),
                 "cropped_points": sum(s["cropped"] for s in scans),
                 "vfm_rows": float(np.mean([_vfm_rows(g) for g in groups])),
                 "sources": [self.sources[s].key for s in scan_src]}
        if self.temporal:
            stats["pairs/shared_segments"] = float(np.mean([a for a, _, _ in shared]))
            frac = [a / b for a, b, _ in shared if b > 0]
            stats["pairs/shared_fraction"] = float(np.mean(frac)) if frac else 0.0
            frac = [a / n for a, _, n in shared if n > 0]
            stats["pairs/aligned_fraction"] = float(np.mean(frac)) if frac else 0.0
        return stack(parts), stats

    def _collate(self, scans, buckets, min_points: int = 0):
        """(SparseBatch, Batch) of one shard's scans with their per-point ids."""
        per_point = {"point_sp": [s["sp"] for s in scans]}
        if self.temporal:  # frame t of each pair in point_tmp0, frame t+n in point_tmp1
            none = [np.full(len(s["tmp"]), -1, np.int32) for s in scans]
            per_point["point_tmp0"] = [s["tmp"] if k % 2 == 0 else none[k] for k, s in enumerate(scans)]
            per_point["point_tmp1"] = [s["tmp"] if k % 2 == 1 else none[k] for k, s in enumerate(scans)]
        if self.cdp_kind is not None:
            per_point["point_cls"] = [s["cls"] for s in scans]
        if self.ppkt:
            per_point["point_pix"] = [s["pix"] for s in scans]
        return collate([s["points"] for s in scans], [s["feats"] for s in scans], self.model_cfg, buckets, per_point,
                       min_points=min_points)

    def _sample(self, scans, key: str, m: int, rng) -> np.ndarray:
        """Up to m points of each scan whose `key` id is set (indices into the padded point array,
        -1 = none): the points whose L_tmp / L_p2s (key "tmp") or PPKT ("pix") terms are averaged.
        A uniform sample keeps each segment's share, and the per-point logits stay small."""
        out = np.full(len(scans) * m, -1, np.int64)
        offs = 0
        for k, s in enumerate(scans):
            seg = np.flatnonzero(s[key] >= 0)
            if len(seg) > m:
                seg = np.sort(rng.choice(seg, m, replace=False))
            out[k * m:k * m + len(seg)] = seg + offs
            offs += len(s["points"])
        return out.astype(np.int32)

    def prefetch(self, start_step: int, stop_step: int, depth: int = 2, workers: int = 0):
        """Yield (step, batch, stats) for start_step..stop_step-1, built `depth` ahead in a thread,
        or by `workers` processes (batches are a function of the step, so they are built in any
        order and delivered in order; what a fast accelerator needs to keep its steps fed)."""
        if workers > 0:
            yield from self._prefetch_processes(start_step, stop_step, depth, workers)
            return
        for s, (batch, stats) in threaded(self.batch, start_step, stop_step, depth):
            yield s, batch, stats

    def _prefetch_processes(self, start_step, stop_step, depth, workers):
        import concurrent.futures as cf
        import multiprocessing as mp

        # spawned, not forked: a fork of a process whose JAX threads run can deadlock
        ctx = mp.get_context("spawn")
        config = self.config.copy_and_resolve_references()
        config.model.maps = resolved_maps(config.model)   # decided here: a worker must not start the backend
        with cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init,
                                    initargs=(config, self.root)) as ex:
            pending, nxt = {}, start_step
            for s in range(start_step, min(stop_step, start_step + workers + depth)):
                pending[s] = ex.submit(_worker_batch, s)
            while nxt < stop_step:
                batch, stats = pending.pop(nxt).result()
                ahead = nxt + workers + depth
                if ahead < stop_step:
                    pending[ahead] = ex.submit(_worker_batch, ahead)
                yield nxt, batch, stats
                nxt += 1


def _vfm_rows(scans) -> int:
    """Superpixels of a shard with pixels and points after the loader: the rows of its L_vfm
    InfoNCE (its chance level is ln of this)."""
    pix = np.unique(np.concatenate([s["pix_ids"].ravel() for s in scans]))
    pts = np.unique(np.concatenate([s["sp"] for s in scans]))
    return len(np.intersect1d(pix[pix >= 0], pts[pts >= 0]))


def _shared_segments(ids0, ids1, kept0, kept1) -> tuple[int, int, int]:
    """Temporal segments of a pair: (present in both frames after the loader, in both frames of
    the prepared pair, in frame t after the loader). The first over the second is what cropping
    left of the pair's signal (it falls with the crop's size); the first over the third says
    whether the two crops cover one place (independent crops and cameras gave about half)."""
    def both(a, b):
        return len(np.intersect1d(a[a >= 0], b[b >= 0]))

    return both(kept0, kept1), both(np.asarray(ids0), np.asarray(ids1)), len(np.unique(kept0[kept0 >= 0]))


_LOADER = None


def _worker_init(config, root):
    global _LOADER
    from ..prepared.pool import die_with_parent

    die_with_parent()
    _LOADER = PretrainLoader(config, root)


def _worker_batch(step):
    return _LOADER.batch(step)
