"""The host loader of pretraining: prepared frames -> padded, static-shape numpy batches.

Per scan: per-source feature normalisation (Eq. 11, statistics from the preparation step),
camera sampling, image / superpixel resizing (intrinsics rescaled), point-pixel matching on the
original points (so LiDAR augmentation never breaks a pair), superpoint ids, then a random
rotation / flip / scaling of the points the network sees. Per batch: voxelisation and kernel maps
(sparse/batch.py), padding of every array to its static capacity.

A batch is a pure function of (seed, step): the sources of its scans and their indices are drawn
from a generator seeded with both, so a resumed run sees exactly the batches it would have seen.
`prefetch()` builds batches in a background thread, off the train step's critical path.
"""
from __future__ import annotations

import dataclasses
import logging
import queue
import threading

import cv2
import numpy as np

from ..data.cache import PreparedSource
from ..data.feature_norm import FeatureNorm
from ..data.projection import perturbed_cameras, project_points
from ..sparse.batch import build_batch, point_features

log = logging.getLogger(__name__)


@dataclasses.dataclass
class SourceEntry:
    key: str
    data: PreparedSource
    share: float
    norm: FeatureNorm
    anchors: list = dataclasses.field(default_factory=list)  # items with a temporal partner


def _drop_over(ids: np.ndarray, cap: int):
    """ids >= cap set to -1 (capacity overflow); returns (ids, number of distinct ids dropped)."""
    over = ids >= cap
    if not over.any():
        return ids, 0
    return np.where(over, -1, ids), len(np.unique(ids[over]))


def _ids_to_classes(ids: np.ndarray, classes) -> np.ndarray:
    cls = np.asarray(classes)
    return np.where(ids >= 0, cls[np.clip(ids, 0, max(len(cls) - 1, 0))] if len(cls) else -1, -1)


def resize_camera(image, ids, K, hw):
    """Image (area), superpixel ids (nearest) and intrinsics rescaled to hw = (H, W).

    Pixel centres sit at integer coordinates, so u' = (u + 0.5) * s - 0.5."""
    h0, w0 = image.shape[:2]
    h, w = hw
    sx, sy = w / w0, h / h0
    img = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    idm = cv2.resize(ids.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST)
    K2 = np.array(K, np.float64)
    K2[0, 0] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return img, idm, K2


def augment_points(points, rng, rotate=True, flip=True, scale=(0.95, 1.05)):
    p = points.astype(np.float64)
    if rotate:
        a = rng.uniform(0, 2 * np.pi)
        c, s = np.cos(a), np.sin(a)
        p = p @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    if flip and rng.random() < 0.5:
        p[:, 1] = -p[:, 1]
    if scale is not None:
        p = p * rng.uniform(*scale)
    return p.astype(np.float32)


class PretrainLoader:
    """Batches for the pretraining step; see the module docstring."""

    def __init__(self, config, dataset_root):
        pc, mc = config.pretrain, config.model
        self.cfg, self.model_cfg = pc, mc
        self.seed = int(config.seed)
        self.sources = []
        for key, sc in sorted(config.data.sources.items()):
            data = PreparedSource(dataset_root, "train", sc.name)
            norm = FeatureNorm.from_stats(data.stats(), mc.in_features, sc.name)
            self.sources.append(SourceEntry(key, data, float(sc.share), norm))
        shares = np.array([s.share for s in self.sources])
        if (shares < 0).any() or shares.sum() <= 0:
            raise ValueError(f"source shares must be >= 0 with a positive sum, got {shares}")
        self.shares = shares / shares.sum()
        self.smax = int(pc.max_superpixels_per_image)
        self.cams = int(pc.cameras_per_scan)
        self.hw = tuple(pc.image_hw)
        self.shards = int(pc.get("num_shards", 1))
        if self.shards < 1 or int(pc.batch_size) % self.shards:
            raise ValueError(f"batch_size {pc.batch_size} must split into num_shards {self.shards} equal shards")
        lc = config.get("loss", {})
        self.temporal = any(lc.get(k, {}).get("enabled", False) for k in ("tmp", "p2s"))
        self.tmax = int(pc.get("max_temporal_segments", 256))
        self.tmp_points = int(pc.get("temporal_points_per_scan", 2048))
        if self.temporal:
            if (int(pc.batch_size) // self.shards) % 2:
                raise ValueError(f"temporal losses pair frames: batch_size / num_shards must be even, got "
                                 f"{pc.batch_size} / {self.shards}")
            for s in self.sources:
                s.anchors = s.data.temporal_anchors()
                if not s.anchors:
                    raise ValueError(f"{s.data.dir}: no temporal segments prepared, but loss.tmp / loss.p2s are on "
                                     "(enable config.data.temporal and run prepare)")
        cdp = lc.get("cdp", {})
        self.cdp_kind = str(cdp.get("superpixels", "seem")) if cdp.get("enabled", False) else None
        self.num_classes = int(cdp.get("num_classes", 0))

    # ------------------------------------------------------------------ one scan
    def _scan(self, entry: SourceEntry, index: int, slot: int, rng, tmp_ids=None, tmp_slot: int = 0) -> dict:
        """One scan's arrays. tmp_ids: its temporal segment ids (pair partners share tmp_slot,
        so one segment has one id in both frames of the pair)."""
        pc = self.cfg
        frame = entry.data[index]
        maps, classes = entry.data.superpixels(index, pc.superpixels)
        cls_maps = None
        if self.cdp_kind is not None:
            cls_maps, cls_of = entry.data.superpixels(index, self.cdp_kind)
            if cls_of is None:
                raise ValueError(f"loss.cdp.superpixels '{self.cdp_kind}' has no classes (use a VFM kind such as 'seem')")
        cams = frame.cameras
        if pc.get("misalignment_percent", 0.0):
            cams = perturbed_cameras(frame, float(pc.misalignment_percent), rng)
        chosen = rng.choice(len(cams), size=min(self.cams, len(cams)), replace=False) if cams else []
        H, W = self.hw
        images = np.zeros((self.cams, H, W, 3), np.uint8)
        pix_ids = np.full((self.cams, H, W), -1, np.int32)
        point_ids = np.full(frame.num_points, -1, np.int32)
        point_cls = np.full(frame.num_points, -1, np.int32)
        dropped = 0
        for c, ci in enumerate(chosen):
            img, ids, K = resize_camera(cams[ci].image, maps[ci], cams[ci].K, self.hw)
            if pc.id_mode == "per_class":
                if classes is None:
                    raise ValueError(f"id_mode per_class needs superpixels with classes, '{pc.superpixels}' has none")
                ids = _ids_to_classes(ids, classes[ci])
                base = slot * self.cams * self.smax  # shared by the cameras of this scan
            elif pc.id_mode == "per_image":
                base = (slot * self.cams + c) * self.smax
            else:
                raise ValueError(f"unknown id_mode {pc.id_mode!r}")
            ids, n_over = _drop_over(ids, self.smax)
            dropped += n_over
            gids = np.where(ids >= 0, ids + base, -1)
            idx, pix, _, _ = project_points(frame.points, K, cams[ci].T_cam_lidar, self.hw)
            if cls_maps is not None:  # VFM class under each matched point (before any flip)
                cmap = _ids_to_classes(cv2.resize(cls_maps[ci].astype(np.int32), (W, H),
                                                  interpolation=cv2.INTER_NEAREST), cls_of[ci])
                pc_cls = cmap[pix[:, 0], pix[:, 1]]
                if (pc_cls >= self.num_classes).any():
                    raise ValueError(f"{entry.data.dir}: VFM class {int(pc_cls.max())} >= loss.cdp.num_classes "
                                     f"{self.num_classes}")
                free = point_cls[idx] < 0
                point_cls[idx[free]] = pc_cls[free]
            if pc.augment.get("image_flip", False) and rng.random() < 0.5:
                # mirror the image, its superpixels and the matched columns together
                img, gids = img[:, ::-1], gids[:, ::-1]
                pix = np.stack([pix[:, 0], W - 1 - pix[:, 1]], axis=1)
            images[c], pix_ids[c] = img, gids
            sp = gids[pix[:, 0], pix[:, 1]]
            free = point_ids[idx] < 0
            point_ids[idx[free]] = sp[free]
        tmp, tmp_dropped = np.full(frame.num_points, -1, np.int32), 0
        if tmp_ids is not None:
            if len(tmp_ids) != frame.num_points:
                raise ValueError(f"{entry.data.dir}: temporal ids of item {index} have {len(tmp_ids)} rows for "
                                 f"{frame.num_points} points (stale cache: re-run prepare)")
            t, tmp_dropped = _drop_over(np.asarray(tmp_ids, np.int32), self.tmax)
            tmp = np.where(t >= 0, t + tmp_slot * self.tmax, -1).astype(np.int32)
        feats = entry.norm(frame.features)
        aug = pc.augment
        pts = augment_points(frame.points, rng, aug.rotate, aug.flip, tuple(aug.scale) if aug.scale else None)
        cap = int(pc.get("max_points_per_scan", 0))
        cropped = 0
        per_point = dict(points=pts, feats=feats.astype(np.float32), sp=point_ids, tmp=tmp, cls=point_cls)
        if cap and len(pts) > cap:  # random subsample, counted in the batch stats
            keep = np.sort(rng.choice(len(pts), cap, replace=False))
            cropped = len(pts) - cap
            per_point = {k: v[keep] for k, v in per_point.items()}
        return dict(per_point, images=images, pix_ids=pix_ids, dropped=dropped, cropped=cropped,
                    tmp_dropped=tmp_dropped)

    # ------------------------------------------------------------------ one batch
    def batch(self, step: int) -> dict:
        """The global batch of `step`: config.pretrain.num_shards sub-batches stacked on axis 0
        (one per data-parallel shard), each with the same static capacities. With temporal
        losses on, scans come in pairs (t, t+n) of one source: slots 2k and 2k+1 of a shard."""
        pc = self.cfg
        rng = np.random.default_rng([self.seed, int(step), 11])
        B = int(pc.batch_size)
        draws = B // 2 if self.temporal else B
        if pc.mixing == "per_batch":
            src = [int(rng.choice(len(self.sources), p=self.shares))] * draws
        elif pc.mixing == "mixed":
            src = [int(s) for s in rng.choice(len(self.sources), size=draws, p=self.shares)]
        else:
            raise ValueError(f"unknown mixing {pc.mixing!r}: 'mixed' or 'per_batch'")
        per = B // self.shards
        scans, scan_src = [], []
        for d, s in enumerate(src):
            entry = self.sources[s]
            if not self.temporal:
                b = d
                scans.append(self._scan(entry, int(rng.integers(len(entry.data))), b % per, rng))
                scan_src.append(s)
                continue
            anchor = entry.anchors[int(rng.integers(len(entry.anchors)))]
            ids, partner, pids = entry.data.temporal(anchor)
            slot = (2 * d) % per
            scans.append(self._scan(entry, anchor, slot, rng, ids, slot // 2))
            scans.append(self._scan(entry, partner, slot + 1, rng, pids, slot // 2))
            scan_src += [s, s]
        groups = [scans[i * per:(i + 1) * per] for i in range(self.shards)]
        mc = self.model_cfg
        buckets = tuple(mc.buckets)
        kw = dict(levels=mc.levels, grid=mc.grid, voxel_size=tuple(mc.voxel_size))
        sbs = [build_batch([s["points"] for s in g], buckets=buckets, **kw) for g in groups]
        top = max(sb.capacity.bucket for sb in sbs)  # one capacity for every shard
        top_pts = max(sb.capacity.points for sb in sbs if sb.capacity.bucket == top)
        sbs = [sb if (sb.capacity.bucket, sb.capacity.points) == (top, top_pts) else
               build_batch([s["points"] for s in g], buckets=(top,), min_points=top_pts, **kw)
               for sb, g in zip(sbs, groups)]
        parts = [self._assemble(sb, g, rng) for sb, g in zip(sbs, groups)]
        out = {k: np.stack([p[k] for p in parts]) for k in parts[0]}
        out["source"] = np.array(scan_src, np.int32).reshape(self.shards, per)
        out["_stats"] = {"bucket": top, "points": sum(len(s["points"]) for s in scans),
                         "dropped_superpixels": sum(s["dropped"] for s in scans),
                         "dropped_temporal_segments": sum(s["tmp_dropped"] for s in scans),
                         "cropped_points": sum(s["cropped"] for s in scans),
                         "sources": [self.sources[s].key for s in scan_src]}
        return out

    def _assemble(self, sb, scans, rng) -> dict:
        P = sb.capacity.points
        n = sum(len(s["points"]) for s in scans)
        feats = point_features(np.concatenate([s["feats"] for s in scans]), P)

        def padded(key, scan_filter=None):
            a = np.full(P, -1, np.int32)
            a[:n] = np.concatenate([s[key] if scan_filter is None or scan_filter(k) else np.full(len(s[key]), -1)
                                    for k, s in enumerate(scans)])
            return a

        out = sb.as_dict()
        out.update(point_feats=feats, point_sp=padded("sp"), images=np.concatenate([s["images"] for s in scans]),
                   pixel_sp=np.concatenate([s["pix_ids"] for s in scans]))
        if self.temporal:  # frame t of each pair in point_tmp0, frame t+n in point_tmp1
            out.update(point_tmp0=padded("tmp", lambda k: k % 2 == 0), point_tmp1=padded("tmp", lambda k: k % 2 == 1))
            out["tmp_sample"] = self._tmp_sample(scans, rng)
        if self.cdp_kind is not None:
            out["point_cls"] = padded("cls")
        return out

    def _tmp_sample(self, scans, rng) -> np.ndarray:
        """Up to temporal_points_per_scan segmented points of each scan (indices into the padded
        point array, -1 = none): the points whose L_tmp / L_p2s terms are averaged. A uniform
        sample keeps each segment's share, and the per-point logits stay small."""
        m = self.tmp_points
        out = np.full(len(scans) * m, -1, np.int64)
        offs = 0
        for k, s in enumerate(scans):
            seg = np.flatnonzero(s["tmp"] >= 0)
            if len(seg) > m:
                seg = np.sort(rng.choice(seg, m, replace=False))
            out[k * m:k * m + len(seg)] = seg + offs
            offs += len(s["points"])
        return out.astype(np.int32)

    def prefetch(self, start_step: int, stop_step: int, depth: int = 2):
        """Yield (step, batch) for start_step..stop_step-1, built `depth` ahead in a thread."""
        q: queue.Queue = queue.Queue(maxsize=max(1, depth))
        stop = threading.Event()

        def work():
            try:
                for s in range(start_step, stop_step):
                    if stop.is_set():
                        return
                    q.put((s, self.batch(s)))
                q.put(None)
            except BaseException as e:  # surface loader errors in the consumer
                q.put(e)

        t = threading.Thread(target=work, daemon=True)
        t.start()
        try:
            while True:
                item = q.get()
                if item is None:
                    return
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()
