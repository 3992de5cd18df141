"""The pretraining objective (Eq. 12): which features go to which loss, with the static segment
counts the losses pool over. The wiring lives here only; the losses are in largead_jax.losses.

Segment id spaces per shard (the loader lays its ids out this way):
- superpixels: scan slot s, camera c -> ids (s * C + c) * max_superpixels_per_image + id
  (per_image) or s * C * max_superpixels_per_image + class (per_class);
- temporal segments: pair k -> ids k * max_temporal_segments + id, shared by its two frames;
  L_tmp and L_p2s contrast each pair alone (the blocks never meet) and average the pairs;
- pixels: scan slot s, camera c, row r, column u -> ((s * C + c) * H + r) * W + u (PPKT).
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from .. import losses

TERMS = ("vfm", "tmp", "p2s", "cdp", "ppkt")


@dataclasses.dataclass(frozen=True)
class Objective:
    terms: tuple              # enabled terms, in TERMS order
    temperature: float        # tau of every InfoNCE
    superpixel_segments: int  # superpixel ids per shard
    temporal_segments: int    # temporal segment ids per shard
    sources: int              # sources of the config (L_cdp pools per source and class)
    classes: int              # VFM classes of L_cdp
    pairs: int = 1            # temporal pairs per shard: L_tmp / L_p2s contrast within each pair

    @classmethod
    def from_config(cls, config) -> "Objective":
        pc, lc = config.pretrain, config.loss
        per = int(pc.batch_size) // int(pc.num_shards)  # scans per shard
        sources = len(config.data.sources)
        # L_cdp contrasts sources: with one source there is nothing to pair
        terms = tuple(t for t in TERMS if lc[t].enabled and (t != "cdp" or sources > 1))
        return cls(terms, float(pc.temperature), per * int(pc.cameras_per_scan) * int(pc.max_superpixels_per_image),
                   per // 2 * int(pc.max_temporal_segments), sources, int(lc.cdp.num_classes), max(per // 2, 1))

    @property
    def temporal(self) -> bool:
        """Whether batches come in temporal pairs (L_tmp or L_p2s on)."""
        return "tmp" in self.terms or "p2s" in self.terms


def loss_weights(loss_cfg, objective: Objective) -> dict:
    """The enabled terms' weights (config.loss): an input of the compiled step, so configs that
    differ only in weights (a sweep) share one compiled step."""
    return {t: jnp.float32(loss_cfg[t].weight) for t in objective.terms}


def cross_source_term(point_emb, batch, num_sources: int, num_classes: int, temperature: float):
    """L_cdp over every pair of sources in the shard: superpoints pooled per (source, VFM class),
    cross_source_loss per pair, averaged over the pairs that share at least one class."""
    sp = batch.sparse
    src = batch.source[jnp.clip(sp.point_batch, 0)]
    cls = batch.point_cls
    ids = jnp.where((cls >= 0) & sp.point_mask, src * num_classes + cls, -1)
    pooled, counts = losses.segment_mean(point_emb, ids, num_sources * num_classes)
    pooled = pooled.reshape(num_sources, num_classes, -1)
    valid = (counts > 0).reshape(num_sources, num_classes)
    total, pairs = 0.0, 0.0
    for m in range(num_sources):
        for n in range(m + 1, num_sources):
            use = (valid[m] & valid[n]).any()
            lmn = losses.cross_source_loss(pooled[m], pooled[n], valid[m], valid[n], temperature)
            total = total + jnp.where(use, lmn, 0.0)
            pairs = pairs + use
    return total / jnp.maximum(pairs, 1.0)


def loss_terms(point_emb, pixel_emb, batch, objective: Objective) -> dict:
    """Every enabled loss term of one shard, unweighted."""
    tau, d = objective.temperature, pixel_emb.shape[-1]
    terms = {}
    if "vfm" in objective.terms:  # L_vfm / L_slic depending on the superpixel kind
        terms["vfm"] = losses.superpixel_loss(point_emb, batch.point_sp, pixel_emb.reshape(-1, d),
                                              batch.pixel_sp.reshape(-1), objective.superpixel_segments, tau)
    T = objective.temporal_segments
    if objective.temporal:
        t0, t1 = batch.point_tmp0, batch.point_tmp1
        # per-point terms on the loader's sample of segmented points (prototypes use every point)
        idx = batch.tmp_sample
        ok = idx >= 0
        qe = point_emb[jnp.maximum(idx, 0)]
        q0, q1 = jnp.where(ok, t0[jnp.maximum(idx, 0)], -1), jnp.where(ok, t1[jnp.maximum(idx, 0)], -1)
    if "tmp" in objective.terms:  # Eq. 4 between the frames of each pair
        terms["tmp"] = losses.temporal_consistency_loss(point_emb, t0, point_emb, t1, T, tau, queries=(qe, q0, qe, q1),
                                                        groups=objective.pairs)
    if "p2s" in objective.terms:  # Eq. 5 within each frame (prototypes "at timestamp t"), averaged
        g = objective.pairs
        terms["p2s"] = 0.5 * (losses.point_to_segment_loss(point_emb, t0, T, tau, queries=(qe, q0), groups=g)
                              + losses.point_to_segment_loss(point_emb, t1, T, tau, queries=(qe, q1), groups=g))
    if "cdp" in objective.terms:  # Eq. 10
        terms["cdp"] = cross_source_term(point_emb, batch, objective.sources, objective.classes, tau)
    if "ppkt" in objective.terms:  # point-to-pixel pairs (PPKT)
        idx = batch.ppkt_sample
        ok = idx >= 0
        pix = batch.point_pix[jnp.maximum(idx, 0)]
        ok &= pix >= 0
        terms["ppkt"] = losses.ppkt_loss(point_emb[jnp.maximum(idx, 0)], pixel_emb.reshape(-1, d)[jnp.maximum(pix, 0)],
                                         ok, tau)
    return terms
