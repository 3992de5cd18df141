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
from ..data.projection import perturbed_cameras, project_points
from ..sparse.batch import build_batch

log = logging.getLogger(__name__)


@dataclasses.dataclass
class SourceEntry:
    key: str
    data: PreparedSource
    share: float
    mean: np.ndarray
    std: np.ndarray
    columns: list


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
            st = data.stats()
            cols = []
            for name in mc.in_features:
                if name not in st["names"]:
                    raise ValueError(f"source {sc.name} has features {st['names']}, not {name!r} (config.model.in_features)")
                cols.append(st["names"].index(name))
            self.sources.append(SourceEntry(key, data, float(sc.share), np.asarray(st["mean"])[cols],
                                            np.asarray(st["std"])[cols], cols))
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
        self.num_segments = int(pc.batch_size) // self.shards * self.cams * self.smax  # per shard

    # ------------------------------------------------------------------ one scan
    def _scan(self, entry: SourceEntry, index: int, slot: int, rng):
        pc = self.cfg
        frame = entry.data[index]
        maps, classes = entry.data.superpixels(index, pc.superpixels)
        cams = frame.cameras
        if pc.get("misalignment_percent", 0.0):
            cams = perturbed_cameras(frame, float(pc.misalignment_percent), rng)
        chosen = rng.choice(len(cams), size=min(self.cams, len(cams)), replace=False) if cams else []
        H, W = self.hw
        images = np.zeros((self.cams, H, W, 3), np.uint8)
        pix_ids = np.full((self.cams, H, W), -1, np.int32)
        point_ids = np.full(frame.num_points, -1, np.int32)
        dropped = 0
        for c, ci in enumerate(chosen):
            img, ids, K = resize_camera(cams[ci].image, maps[ci], cams[ci].K, self.hw)
            if pc.id_mode == "per_class":
                if classes is None:
                    raise ValueError(f"id_mode per_class needs superpixels with classes, '{pc.superpixels}' has none")
                cls = np.asarray(classes[ci])
                ids = np.where(ids >= 0, cls[np.maximum(ids, 0)], -1)
                base = slot * self.cams * self.smax  # shared by the cameras of this scan
            elif pc.id_mode == "per_image":
                base = (slot * self.cams + c) * self.smax
            else:
                raise ValueError(f"unknown id_mode {pc.id_mode!r}")
            over = ids >= self.smax
            if over.any():  # capacity overflow: counted and reported, never silent
                dropped += len(np.unique(ids[over]))
                ids = np.where(over, -1, ids)
            gids = np.where(ids >= 0, ids + base, -1)
            idx, pix, _, _ = project_points(frame.points, K, cams[ci].T_cam_lidar, self.hw)
            if pc.augment.get("image_flip", False) and rng.random() < 0.5:
                # mirror the image, its superpixels and the matched columns together
                img, gids = img[:, ::-1], gids[:, ::-1]
                pix = np.stack([pix[:, 0], W - 1 - pix[:, 1]], axis=1)
            images[c], pix_ids[c] = img, gids
            sp = gids[pix[:, 0], pix[:, 1]]
            free = point_ids[idx] < 0
            point_ids[idx[free]] = sp[free]
        feats = (frame.features[:, entry.columns] - entry.mean) / entry.std
        aug = pc.augment
        pts = augment_points(frame.points, rng, aug.rotate, aug.flip, tuple(aug.scale) if aug.scale else None)
        cap = int(pc.get("max_points_per_scan", 0))
        cropped = 0
        if cap and len(pts) > cap:  # random subsample, counted in the batch stats
            keep = np.sort(rng.choice(len(pts), cap, replace=False))
            cropped = len(pts) - cap
            pts, feats, point_ids = pts[keep], feats[keep], point_ids[keep]
        return pts, feats.astype(np.float32), point_ids, images, pix_ids, dropped, cropped

    # ------------------------------------------------------------------ one batch
    def batch(self, step: int) -> dict:
        """The global batch of `step`: config.pretrain.num_shards sub-batches stacked on axis 0
        (one per data-parallel shard), each with the same static capacities."""
        pc = self.cfg
        rng = np.random.default_rng([self.seed, int(step), 11])
        B = int(pc.batch_size)
        if pc.mixing == "per_batch":
            src = [int(rng.choice(len(self.sources), p=self.shares))] * B
        elif pc.mixing == "mixed":
            src = [int(s) for s in rng.choice(len(self.sources), size=B, p=self.shares)]
        else:
            raise ValueError(f"unknown mixing {pc.mixing!r}: 'mixed' or 'per_batch'")
        per = B // self.shards
        scans = []
        for b, s in enumerate(src):
            entry = self.sources[s]
            scans.append(self._scan(entry, int(rng.integers(len(entry.data))), b % per, rng))
        groups = [scans[i * per:(i + 1) * per] for i in range(self.shards)]
        mc = self.model_cfg
        buckets = tuple(mc.buckets)
        kw = dict(levels=mc.levels, grid=mc.grid, voxel_size=tuple(mc.voxel_size))
        sbs = [build_batch([s[0] for s in g], buckets=buckets, **kw) for g in groups]
        top = max(sb.capacity.bucket for sb in sbs)  # one capacity for every shard
        sbs = [sb if sb.capacity.bucket == top else build_batch([s[0] for s in g], buckets=(top,), **kw)
               for sb, g in zip(sbs, groups)]
        parts = [self._assemble(sb, g) for sb, g in zip(sbs, groups)]
        out = {k: np.stack([p[k] for p in parts]) for k in parts[0]}
        out["source"] = np.array(src, np.int32).reshape(self.shards, per)
        out["_stats"] = {"bucket": top, "points": sum(len(s[0]) for s in scans),
                         "dropped_superpixels": sum(s[5] for s in scans), "cropped_points": sum(s[6] for s in scans),
                         "sources": [self.sources[s].key for s in src]}
        return out

    def _assemble(self, sb, scans) -> dict:
        mc = self.model_cfg
        P = sb.capacity.points
        n = sum(len(s[0]) for s in scans)
        feats = np.zeros((P, len(mc.in_features) + 1), np.float32)
        feats[:n, :-1] = np.concatenate([s[1] for s in scans])
        feats[:n, -1] = 1.0  # occupancy channel
        point_sp = np.full(P, -1, np.int32)
        point_sp[:n] = np.concatenate([s[2] for s in scans])
        out = sb.as_dict()
        out.update(point_feats=feats, point_sp=point_sp, images=np.concatenate([s[3] for s in scans]),
                   pixel_sp=np.concatenate([s[4] for s in scans]))
        return out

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
