"""The pretraining losses of LargeAD as pure, jit-able functions on padded arrays.

Conventions: features are (N, D) arrays (L2-normalised by the heads); segment ids are (N,) int
arrays where ids < 0 (and ids >= num_segments) mean "no segment" and are ignored, so padding
rows just carry -1. `num_segments` is static. Nothing here loops over segments in Python:
pooling is `jax.ops.segment_sum` / `segment_max`, so every loss jit-compiles to a fixed graph.
Empty segments are masked out of every InfoNCE (neither positive nor negative).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

_NEG = -1e9


def _valid_ids(ids, num_segments):
    ok = (ids >= 0) & (ids < num_segments)
    return ok, jnp.where(ok, ids, num_segments)  # invalid rows go to a dropped extra segment


def segment_mean(values, segment_ids, num_segments: int):
    """Mean of the rows of `values` (N, D) per segment -> (pooled (S, D), counts (S,)).

    Empty segments pool to zeros with count 0.
    """
    ok, safe = _valid_ids(segment_ids, num_segments)
    s = jax.ops.segment_sum(jnp.where(ok[:, None], values, 0), safe, num_segments=num_segments + 1)[:-1]
    c = jax.ops.segment_sum(ok.astype(values.dtype), safe, num_segments=num_segments + 1)[:-1]
    return s / jnp.maximum(c, 1)[:, None], c


def segment_max(values, segment_ids, num_segments: int):
    """Element-wise max of the rows per segment -> (pooled (S, D), counts (S,)); empty -> 0."""
    ok, safe = _valid_ids(segment_ids, num_segments)
    m = jax.ops.segment_max(jnp.where(ok[:, None], values, -jnp.inf), safe, num_segments=num_segments + 1)[:-1]
    c = jax.ops.segment_sum(ok.astype(values.dtype), safe, num_segments=num_segments + 1)[:-1]
    return jnp.where(c[:, None] > 0, m, 0.0), c


def info_nce(queries, keys, temperature: float = 0.07, mask=None):
    """Eq. 2: L = -1/M sum_i log( exp(<q_i, k_i>/tau) / sum_j exp(<q_i, k_j>/tau) ).

    Row i of `queries` is positive with row i of `keys`; the negatives are the other valid rows
    of `keys`. mask: (M,) bool valid rows (default all); the mean runs over valid rows. Returns 0
    when no row is valid.
    """
    m = queries.shape[0]
    mask = jnp.ones((m,), bool) if mask is None else mask
    logits = (queries @ keys.T) / temperature
    logits = jnp.where(mask[None, :], logits, _NEG)
    logp = jax.nn.log_softmax(logits, axis=1)
    per_row = -jnp.diagonal(logp)
    n = jnp.maximum(mask.sum(), 1)
    return jnp.where(mask, per_row, 0.0).sum() / n


def superpixel_loss(point_feats, point_ids, pixel_feats, pixel_ids, num_segments: int, temperature: float = 0.07,
                    normalize: bool = False):
    """L_slic (Eq. 2) / L_vfm (Eq. 3): superpixel-driven image-to-LiDAR contrast.

    Point embeddings (N, D) are mean-pooled by superpoint id, pixel embeddings (P, D) by
    superpixel id (-1 = none); superpixels non-empty on both sides are kept, and
    info_nce(queries = pooled pixels, keys = pooled points). No re-normalisation after pooling
    unless `normalize` (SLidR pools normalised features and contrasts the means as they are).
    """
    k, ck = segment_mean(point_feats, point_ids, num_segments)
    q, cq = segment_mean(pixel_feats, pixel_ids, num_segments)
    if normalize:
        k, q = _l2(k), _l2(q)
    return info_nce(q, k, temperature, (ck > 0) & (cq > 0))


def _l2(x):
    return x * jax.lax.rsqrt(jnp.maximum(jnp.sum(x * x, axis=-1, keepdims=True), 1e-12))  # finite grad at 0


def _points_to_prototypes(point_feats, point_ids, protos, proto_valid, num_segments, temperature, groups: int = 1):
    """Mean over segments of the mean over their points of -log softmax_j(<f_p, c_j>/tau)[seg(p)],
    over the segments that have points and a valid prototype.

    groups: the ids form `groups` equal blocks (one per temporal pair of a shard) that never meet:
    a point's softmax runs over the prototypes of its own block, and the result is the mean over
    the blocks that have a segment of each block's mean over its segments (Eq. 4 and 5 contrast
    within one pair; blocks without a segment are left out)."""
    if num_segments % groups:
        raise ValueError(f"{num_segments} segments do not split into {groups} equal groups")
    size = num_segments // groups
    ok, safe = _valid_ids(point_ids, num_segments)
    row = jnp.minimum(safe, num_segments - 1)
    logits = (point_feats @ protos.T) / temperature
    valid = proto_valid[None, :]
    if groups > 1:
        valid = valid & ((jnp.arange(num_segments) // size)[None, :] == (row // size)[:, None])
    logits = jnp.where(valid, logits, _NEG)
    logp = jax.nn.log_softmax(logits, axis=1)
    pos = jnp.take_along_axis(logp, row[:, None], axis=1)[:, 0]
    use = ok & proto_valid[row]
    per_seg, counts = segment_mean(-pos[:, None], jnp.where(use, point_ids, -1), num_segments)
    seg_ok = counts > 0
    if groups == 1:
        return jnp.where(seg_ok, per_seg[:, 0], 0.0).sum() / jnp.maximum(seg_ok.sum(), 1)
    g_sum = jnp.where(seg_ok, per_seg[:, 0], 0.0).reshape(groups, size).sum(1)
    g_n = seg_ok.reshape(groups, size).sum(1)
    return jnp.where(g_n > 0, g_sum / jnp.maximum(g_n, 1), 0.0).sum() / jnp.maximum((g_n > 0).sum(), 1)


def temporal_consistency_loss(feats_t, seg_t, feats_t1, seg_t1, num_segments: int, temperature: float = 0.07,
                              queries=None, groups: int = 1):
    """L_tmp = L^{t->t+1} + L^{t+1->t} (Eq. 4, made symmetric as the paper says).

    L^{t->t+1}: each point of frame t in temporal segment i is contrasted against the mean
    features of the segments of frame t+1; the positive is segment i's mean, the negatives the
    other segments' means. Our reading of the 1/M_k normalisation: point losses are averaged
    within a segment, then over the segments present in both frames.
    queries: optional (q_feats_t, q_seg_t, q_feats_t1, q_seg_t1), the points whose terms are
    averaged (e.g. a sample of each frame); the segment means always use every point.
    groups: several pairs in one id space, as equal blocks of ids: each pair is contrasted alone
    and the pairs' losses are averaged (see _points_to_prototypes).
    """
    c1, n1 = segment_mean(feats_t1, seg_t1, num_segments)
    c0, n0 = segment_mean(feats_t, seg_t, num_segments)
    both = (n0 > 0) & (n1 > 0)
    qf0, qs0, qf1, qs1 = (feats_t, seg_t, feats_t1, seg_t1) if queries is None else queries
    fwd = _points_to_prototypes(qf0, qs0, c1, both, num_segments, temperature, groups)
    bwd = _points_to_prototypes(qf1, qs1, c0, both, num_segments, temperature, groups)
    return fwd + bwd


def point_to_segment_loss(feats, seg, num_segments: int, temperature: float = 0.07, queries=None, groups: int = 1):
    """L_p2s (Eq. 5). The paper's sum over (j, a) is ill-formed; our reading: the prototypes
    c_j are the element-wise max-pooled point features of each segment (the text says
    max-pooling), and each point a of segment i is classified over all prototypes with c_i as the
    positive; losses are averaged over the N_k points of a segment, then over the M_k segments.
    queries: optional (q_feats, q_seg), the points whose terms are averaged (prototypes always
    pool every point). groups: as in temporal_consistency_loss.
    The prototypes are max-pools of unit vectors, not renormalised: the reading of the text as
    written (max-pooling, then the same InfoNCE form as Eq. 4 with its segment means, which are
    not renormalised either); a max-pool's norm grows with the segment's spread, which sharpens
    the softmax of large segments.
    """
    c, n = segment_max(feats, seg, num_segments)
    qf, qs = (feats, seg) if queries is None else queries
    return _points_to_prototypes(qf, qs, c, n > 0, num_segments, temperature, groups)


def cross_source_loss(keys_m, keys_n, valid_m, valid_n, temperature: float = 0.07, symmetric: bool = True):
    """L_cdp (Eq. 10) between the superpoint embeddings of two sources m and n.

    The paper pairs superpoint i of source m with superpoint i of source n without saying what
    makes them correspond. Our definition: rows are aligned by the VFM class of their superpixel
    (superpoints pooled per class, `superpoints(..., id_mode="per_class")`), so row i of both
    inputs is "the points that the VFM called class i" in each source. Positives are the classes
    present in both sources; the negatives of a row of m are the other classes present in n.
    keys_*: (S, D) pooled embeddings; valid_*: (S,) bool. Symmetric (m->n + n->m) by default.
    """
    both = valid_m & valid_n
    m_to_n = _masked_nce(keys_m, keys_n, both, valid_n, temperature)
    if not symmetric:
        return m_to_n
    return 0.5 * (m_to_n + _masked_nce(keys_n, keys_m, both, valid_m, temperature))


def _masked_nce(q, k, rows, cols, temperature):
    logits = jnp.where(cols[None, :], (q @ k.T) / temperature, _NEG)
    per_row = -jnp.diagonal(jax.nn.log_softmax(logits, axis=1))
    return jnp.where(rows, per_row, 0.0).sum() / jnp.maximum(rows.sum(), 1)


def ppkt_loss(point_feats, pixel_feats, mask=None, temperature: float = 0.07):
    """PPKT's point-to-pixel loss (the baseline of Table "pre_nuscenes"): row p of point_feats
    (a matched point) is positive with row p of pixel_feats (the pixel it projects to); the other
    sampled pairs' pixels are negatives. Same form as info_nce with points as queries."""
    return info_nce(point_feats, pixel_feats, temperature, mask)


# ----------------------------------------------------------------------- downstream segmentation
def _lovasz_grad(gt_sorted):
    """Gradient of the Lovasz extension of the Jaccard loss at sorted errors (Berman et al. 2018,
    Alg. 1): with g = cumulative ground truth, J_i = 1 - (G - g_i) / (G + i + 1 - g_i); grad =
    J_i - J_{i-1}."""
    gts = gt_sorted.sum()
    inter = gts - jnp.cumsum(gt_sorted)
    union = gts + jnp.cumsum(1.0 - gt_sorted)
    jac = 1.0 - inter / jnp.maximum(union, 1e-12)
    return jnp.concatenate([jac[:1], jac[1:] - jac[:-1]])


def lovasz_softmax(probs, labels, mask=None):
    """Lovasz-Softmax loss (N, C) probabilities vs (N,) int labels, averaged over the classes
    present among the valid rows (`mask`, default all); rows outside the mask take no part (they
    sort last with zero error, so they change neither the ranking nor the Jaccard terms of the
    valid rows). Returns 0 when no row is valid."""
    n, c = probs.shape
    mask = jnp.ones((n,), bool) if mask is None else mask
    fg = jax.nn.one_hot(labels, c, dtype=probs.dtype) * mask[:, None]
    err = jnp.where(mask[:, None], jnp.abs(fg - probs), -1.0)   # masked rows sort last
    order = jnp.argsort(-err, axis=0)
    err_s = jnp.take_along_axis(err, order, axis=0)
    fg_s = jnp.take_along_axis(fg, order, axis=0)
    grads = jax.vmap(_lovasz_grad, in_axes=1, out_axes=1)(fg_s)
    per_class = jnp.sum(jnp.maximum(err_s, 0.0) * grads, axis=0)
    present = fg.sum(0) > 0
    return jnp.where(present, per_class, 0.0).sum() / jnp.maximum(present.sum(), 1)


def segmentation_loss(logits, labels, mask=None, ignore_index: int = 0, lovasz_weight: float = 1.0):
    """Fine-tuning loss: cross-entropy + Lovasz-Softmax over the rows that are valid (`mask`) and
    not labelled `ignore_index`; the ignore class is also never a target of the softmax."""
    n, c = logits.shape
    mask = jnp.ones((n,), bool) if mask is None else mask
    valid = mask & (labels != ignore_index)
    if 0 <= ignore_index < c:
        logits = logits.at[:, ignore_index].set(_NEG)
    ce = -jnp.take_along_axis(jax.nn.log_softmax(logits, axis=1), labels[:, None], axis=1)[:, 0]
    ce = jnp.where(valid, ce, 0.0).sum() / jnp.maximum(valid.sum(), 1)
    return ce + lovasz_weight * lovasz_softmax(jax.nn.softmax(logits, axis=1), labels, valid)
