"""Each loss against a plain numpy loop over segments, with padding, empty segments and
permuted ids."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from largead_jax import losses

TAU = 0.07


def _l2(x):
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _logsoftmax_row(logits, i):
    m = logits.max()
    return logits[i] - m - np.log(np.exp(logits - m).sum())


def np_info_nce(q, k, valid, tau=TAU):
    rows = [i for i in range(len(q)) if valid[i]]
    if not rows:
        return 0.0
    total = 0.0
    for i in rows:
        logits = np.array([q[i] @ k[j] / tau for j in rows])
        total -= _logsoftmax_row(logits, rows.index(i))
    return total / len(rows)


def np_pool(values, ids, S, how="mean"):
    pooled = np.zeros((S, values.shape[1]))
    counts = np.zeros(S)
    for s in range(S):
        rows = [r for r in range(len(ids)) if ids[r] == s]
        counts[s] = len(rows)
        if rows:
            pooled[s] = values[rows].mean(0) if how == "mean" else values[rows].max(0)
    return pooled, counts


def np_points_to_protos(feats, ids, protos, proto_ok, S, tau=TAU):
    per_seg = []
    cols = [j for j in range(S) if proto_ok[j]]
    for s in range(S):
        if not proto_ok[s]:
            continue
        rows = [r for r in range(len(ids)) if ids[r] == s]
        if not rows:
            continue
        vals = []
        for r in rows:
            logits = np.array([feats[r] @ protos[j] / tau for j in cols])
            vals.append(-_logsoftmax_row(logits, cols.index(s)))
        per_seg.append(np.mean(vals))
    return float(np.mean(per_seg)) if per_seg else 0.0


@pytest.fixture
def data():
    rng = np.random.default_rng(0)
    S = 7
    pts = _l2(rng.normal(size=(40, 8)))
    pix = _l2(rng.normal(size=(60, 8)))
    # segment 3 empty on the point side, 5 empty on the pixel side, 6 empty on both; padding -1
    pid = rng.choice([0, 1, 2, 4, 5, -1], size=40)
    qid = rng.choice([0, 1, 2, 3, 4, -1], size=60)
    return S, pts.astype(np.float32), pid, pix.astype(np.float32), qid


def test_info_nce_matches_numpy(data):
    rng = np.random.default_rng(1)
    q, k = _l2(rng.normal(size=(6, 5))), _l2(rng.normal(size=(6, 5)))
    valid = np.array([1, 1, 0, 1, 0, 1], bool)
    np.testing.assert_allclose(losses.info_nce(q, k, TAU, valid), np_info_nce(q, k, valid), rtol=1e-5)
    np.testing.assert_allclose(losses.info_nce(q, k, TAU), np_info_nce(q, k, np.ones(6, bool)), rtol=1e-5)
    assert float(losses.info_nce(q, k, TAU, np.zeros(6, bool))) == 0.0


def test_segment_pooling_matches_numpy(data):
    S, pts, pid, _, _ = data
    for how, fn in (("mean", losses.segment_mean), ("max", losses.segment_max)):
        pooled, counts = fn(pts, pid, S)
        ref, rc = np_pool(pts, pid, S, how)
        np.testing.assert_allclose(pooled, ref, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(counts, rc)
    # ids beyond num_segments are ignored like -1
    pooled, counts = losses.segment_mean(pts, np.where(pid == 5, 99, pid), S)
    assert counts[5] == 0 and (np.asarray(pooled[5]) == 0).all()


def test_superpixel_loss_matches_numpy_and_ignores_id_permutation(data):
    S, pts, pid, pix, qid = data
    k, ck = np_pool(pts, pid, S)
    q, cq = np_pool(pix, qid, S)
    ref = np_info_nce(q, k, (ck > 0) & (cq > 0))
    got = jax.jit(losses.superpixel_loss, static_argnums=4)(pts, pid, pix, qid, S)
    np.testing.assert_allclose(got, ref, rtol=1e-5)
    perm = np.random.default_rng(2).permutation(S)
    remap = lambda ids: np.where(ids >= 0, perm[np.maximum(ids, 0)], -1)  # noqa: E731
    np.testing.assert_allclose(losses.superpixel_loss(pts, remap(pid), pix, remap(qid), S), ref, rtol=1e-5)
    # rows of padding never matter
    pad_pts = np.concatenate([pts, np.ones((5, 8), np.float32)])
    pad_pid = np.concatenate([pid, -np.ones(5, int)])
    np.testing.assert_allclose(losses.superpixel_loss(pad_pts, pad_pid, pix, qid, S), ref, rtol=1e-5)


def test_temporal_consistency_loss_matches_numpy(data):
    S, pts, pid, pix, qid = data
    c1, n1 = np_pool(pix, qid, S)
    c0, n0 = np_pool(pts, pid, S)
    both = (n0 > 0) & (n1 > 0)
    ref = np_points_to_protos(pts, pid, c1, both, S) + np_points_to_protos(pix, qid, c0, both, S)
    np.testing.assert_allclose(losses.temporal_consistency_loss(pts, pid, pix, qid, S), ref, rtol=1e-5)


def test_point_to_segment_loss_matches_numpy(data):
    S, pts, pid, _, _ = data
    c, n = np_pool(pts, pid, S, "max")
    ref = np_points_to_protos(pts, pid, c, n > 0, S)
    np.testing.assert_allclose(losses.point_to_segment_loss(pts, pid, S), ref, rtol=1e-5)
    perm = np.random.default_rng(3).permutation(S)
    np.testing.assert_allclose(losses.point_to_segment_loss(pts, np.where(pid >= 0, perm[np.maximum(pid, 0)], -1), S),
                               ref, rtol=1e-5)


def test_pairs_in_one_shard_are_contrasted_alone_and_averaged():
    """Two temporal pairs in one id space (ids k * T + id): each pair's loss is the loss of that
    pair alone (the other pair's segments are no negatives), and the shard's value is their mean."""
    rng = np.random.default_rng(5)
    T = 6
    f0, f1 = (_l2(rng.normal(size=(2, 30, 8))).astype(np.float32) for _ in range(2))
    s0, s1 = rng.choice([0, 1, 2, 3, -1], size=(2, 30)), rng.choice([0, 1, 2, 4, 5, -1], size=(2, 30))
    glob = lambda s: np.concatenate([np.where(s[k] >= 0, s[k] + k * T, -1) for k in range(2)])  # noqa: E731
    F0, F1 = f0.reshape(60, 8), f1.reshape(60, 8)
    alone = [float(losses.temporal_consistency_loss(f0[k], s0[k], f1[k], s1[k], T)) for k in range(2)]
    got = float(losses.temporal_consistency_loss(F0, glob(s0), F1, glob(s1), 2 * T, groups=2))
    np.testing.assert_allclose(got, np.mean(alone), rtol=1e-5)
    mixed = float(losses.temporal_consistency_loss(F0, glob(s0), F1, glob(s1), 2 * T))  # the old wiring differs
    assert abs(mixed - got) > 1e-3
    alone = [float(losses.point_to_segment_loss(f0[k], s0[k], T)) for k in range(2)]
    got = float(losses.point_to_segment_loss(F0, glob(s0), 2 * T, groups=2))
    np.testing.assert_allclose(got, np.mean(alone), rtol=1e-5)
    # a pair without segments is left out of the mean
    empty = np.where(np.arange(60) < 30, glob(s0), -1)
    np.testing.assert_allclose(float(losses.point_to_segment_loss(F0, empty, 2 * T, groups=2)), alone[0], rtol=1e-5)
    with pytest.raises(ValueError, match="equal groups"):
        losses.point_to_segment_loss(F0, glob(s0), 2 * T + 1, groups=2)


def test_cross_source_loss_matches_numpy():
    rng = np.random.default_rng(4)
    km, kn = _l2(rng.normal(size=(6, 5))), _l2(rng.normal(size=(6, 5)))
    vm = np.array([1, 1, 0, 1, 1, 0], bool)
    vn = np.array([1, 0, 1, 1, 1, 0], bool)

    def one_way(q, k, rows, cols):
        out = []
        for i in np.nonzero(rows)[0]:
            c = list(np.nonzero(cols)[0])
            logits = np.array([q[i] @ k[j] / TAU for j in c])
            out.append(-_logsoftmax_row(logits, c.index(i)))
        return np.mean(out)

    both = vm & vn
    ref = 0.5 * (one_way(km, kn, both, vn) + one_way(kn, km, both, vm))
    np.testing.assert_allclose(losses.cross_source_loss(km, kn, vm, vn), ref, rtol=1e-5)
    np.testing.assert_allclose(losses.cross_source_loss(km, kn, vm, vn, symmetric=False), one_way(km, kn, both, vn),
                               rtol=1e-5)


def test_ppkt_is_pairwise_info_nce():
    rng = np.random.default_rng(5)
    a, b = _l2(rng.normal(size=(9, 4))), _l2(rng.normal(size=(9, 4)))
    np.testing.assert_allclose(losses.ppkt_loss(a, b), np_info_nce(a, b, np.ones(9, bool)), rtol=1e-5)


def test_losses_fall_when_embeddings_align(data):
    S, pts, pid, _, _ = data
    # pixels equal to their superpoint's mean direction: the loss is lower than for random pixels
    k, ck = np_pool(pts, pid, S)
    aligned = np.repeat(_l2(k + 1e-6), 5, axis=0).astype(np.float32)
    ids = np.repeat(np.arange(S), 5)
    rand = _l2(np.random.default_rng(6).normal(size=aligned.shape)).astype(np.float32)
    assert float(losses.superpixel_loss(pts, pid, aligned, ids, S)) < float(losses.superpixel_loss(pts, pid, rand, ids, S))


def _lovasz_numpy(probs, labels):
    """Berman et al.'s Lovasz-Softmax written out with loops (classes present only)."""
    losses_c = []
    for c in range(probs.shape[1]):
        fg = (labels == c).astype(np.float64)
        if fg.sum() == 0:
            continue
        err = np.abs(fg - probs[:, c])
        order = np.argsort(-err, kind="stable")
        e, g = err[order], fg[order]
        total, jac_prev, loss = g.sum(), 0.0, 0.0
        for i in range(len(e)):
            inter = total - g[: i + 1].sum()
            union = total + (1 - g[: i + 1]).sum()
            jac = 1 - inter / union
            loss += e[i] * (jac - jac_prev)
            jac_prev = jac
        losses_c.append(loss)
    return float(np.mean(losses_c)) if losses_c else 0.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lovasz_softmax_matches_numpy_with_mask_and_absent_classes(seed):
    rng = np.random.default_rng(seed)
    n, c = 40, 6
    logits = rng.normal(size=(n, c))
    probs = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    labels = rng.choice([0, 1, 3, 4], size=n)          # classes 2 and 5 absent
    mask = rng.random(n) < 0.7
    got = float(losses.lovasz_softmax(jnp.asarray(probs, jnp.float32), jnp.asarray(labels), jnp.asarray(mask)))
    np.testing.assert_allclose(got, _lovasz_numpy(probs[mask], labels[mask]), rtol=1e-5, atol=1e-6)
    # the rows outside the mask really take no part
    other = probs.copy()
    other[~mask] = rng.dirichlet(np.ones(c), size=(~mask).sum())
    got2 = float(losses.lovasz_softmax(jnp.asarray(other, jnp.float32), jnp.asarray(labels), jnp.asarray(mask)))
    np.testing.assert_allclose(got2, got, rtol=1e-6)


def test_lovasz_is_zero_for_perfect_predictions_and_differentiable():
    labels = np.array([1, 2, 2, 0, 1])
    perfect = np.eye(3)[labels]
    assert float(losses.lovasz_softmax(jnp.asarray(perfect), jnp.asarray(labels))) == pytest.approx(0.0, abs=1e-7)
    g = jax.grad(lambda p: losses.lovasz_softmax(jax.nn.softmax(p), jnp.asarray(labels)))(jnp.zeros((5, 3)))
    assert np.isfinite(np.asarray(g)).all() and np.abs(np.asarray(g)).sum() > 0


def test_segmentation_loss_is_ce_plus_lovasz_on_valid_non_ignored_rows():
    rng = np.random.default_rng(3)
    n, c = 30, 5
    logits = rng.normal(size=(n, c)).astype(np.float32)
    labels = rng.integers(0, c, n)
    mask = rng.random(n) < 0.8
    got = float(losses.segmentation_loss(jnp.asarray(logits), jnp.asarray(labels), jnp.asarray(mask), 0, 1.0))
    keep = mask & (labels != 0)
    lg = logits[:, 1:]                                  # the ignore class is never a target
    logp = lg - np.log(np.exp(lg).sum(1, keepdims=True))
    ce = -logp[keep, labels[keep] - 1].mean()
    p = np.concatenate([np.zeros((n, 1)), np.exp(logp)], 1)
    np.testing.assert_allclose(got, ce + _lovasz_numpy(p[keep], labels[keep]), rtol=1e-5)
