"""Doc 003 features: the compiled kernel against a brute-force per-point loop and an analytic plane."""

import numpy as np
import pytest

from terrainstudio.learn.cot.features import (
    FEATURE_COLUMNS, FeatureConfig, compute_features, feature_set_columns, feature_set_names, ground_plane, rgb_to_lab,
)


def _brute(P, C, Q, cfg, origin, normal):
    """Independent reference: one numpy neighbourhood per query (a Python loop over queries)."""
    lab = rgb_to_lab(C)
    out = np.zeros((len(Q), 23))
    for m, q in enumerate(Q):
        d = np.linalg.norm(P - q, axis=1)
        own = int(np.argmin(d))
        out[m, 0:3], out[m, 3:6] = C[own], lab[own]
        nc = d <= cfg.r_colour
        out[m, 6:9] = C[nc].mean(0)
        out[m, 9:12] = lab[nc].mean(0)
        ng = d <= cfg.r_geom
        h = (P[ng] - origin) @ normal
        out[m, 12] = (q - origin) @ normal
        out[m, 13], out[m, 14], out[m, 15] = h.mean(), h.std(), h.max() - h.min()
        cov = np.cov(P[ng].T, bias=True)
        l3, l2, l1 = np.linalg.eigvalsh(cov)
        out[m, 16:20] = [(l1 - l2) / l1, (l2 - l3) / l1, l3 / l1, l3 / (l1 + l2 + l3)]
        knn = np.argsort(d, kind="stable")[: cfg.k_normal]
        knn = knn[d[knn] <= cfg.r_geom]
        X = P[knn] - P[knn].mean(0)
        n = np.linalg.svd(X)[2][-1]  # least-squares plane normal
        out[m, 20:23] = n if n @ normal >= 0 else -n
    return out


def _cloud(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 4, (n, 2))
    z = 0.1 * np.sin(2 * xy[:, 0]) + 0.05 * xy[:, 1] + rng.normal(0, 0.01, n)
    P = np.column_stack([xy, z]) + np.array([431250.0, 5_512_300.0, 250.0])  # georeferenced (UTM-like)
    C = rng.uniform(0, 1, (n, 3))
    return P, C


def test_features_match_brute_force_loop():
    P, C = _cloud()
    cfg = FeatureConfig()
    origin, normal = ground_plane(P)
    F, cnt = compute_features(P, C, cfg=cfg)
    inner = np.flatnonzero((P[:, 0] - P[:, 0].min() > 0.5) & (P[:, 1] - P[:, 1].min() > 0.5))[:300]
    ref = _brute(P, C, P[inner], cfg, origin, normal)
    np.testing.assert_allclose(F[inner, :12], ref[:, :12], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(F[inner, 12:16], ref[:, 12:16], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(F[inner, 16:20], ref[:, 16:20], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(F[inner, 20:23], ref[:, 20:23], atol=1e-6)
    assert (cnt[inner] == [int((np.linalg.norm(P - P[i], axis=1) <= 0.3).sum()) for i in inner]).all()


def test_features_at_queries_match_brute_force():
    P, C = _cloud(seed=1)
    rng = np.random.default_rng(2)
    Q = np.column_stack([rng.uniform(0.5, 3.5, (200, 2)), np.zeros(200)]) + np.array([431250.0, 5_512_300.0, 250.0])
    Q[:, 2] += 0.1 * np.sin(2 * (Q[:, 0] - 431250.0)) + 0.05 * (Q[:, 1] - 5_512_300.0)
    Q[:50] = P[:50]  # queries exactly on cloud points
    cfg = FeatureConfig()
    origin, normal = ground_plane(P)
    F, _ = compute_features(P, C, queries=Q, cfg=cfg)
    ref = _brute(P, C, Q, cfg, origin, normal)
    np.testing.assert_allclose(F[:, :12], ref[:, :12], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(F[:, 12:20], ref[:, 12:20], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(F[:, 20:23], ref[:, 20:23], atol=1e-6)


def test_analytic_plane():
    """Points on z = 0.2 x - 0.1 y: normals, planarity 1, scattering 0, heights 0, the plane's own normal."""
    rng = np.random.default_rng(3)
    xy = rng.uniform(-3, 3, (5000, 2))
    P = np.column_stack([xy, 0.2 * xy[:, 0] - 0.1 * xy[:, 1] + 1.5])
    C = np.tile([0.2, 0.4, 0.6], (len(P), 1))
    F, cnt = compute_features(P, C)
    n_true = np.array([-0.2, 0.1, 1.0]) / np.linalg.norm([-0.2, 0.1, 1.0])
    origin, normal = ground_plane(P)
    np.testing.assert_allclose(normal, n_true, atol=1e-12)
    inner = (np.abs(xy) < 2.5).all(1)
    np.testing.assert_allclose(F[inner, 20:23], np.broadcast_to(n_true, (inner.sum(), 3)), atol=1e-8)
    np.testing.assert_allclose(F[inner, 12:16], 0.0, atol=1e-9)
    np.testing.assert_allclose(F[inner, 18:20], 0.0, atol=1e-9)  # scattering, curvature
    np.testing.assert_allclose(F[inner, 16] + F[inner, 17], 1.0, atol=1e-9)  # linearity + planarity = 1 on a plane
    # constant colour: own = mean; Lab of a known sRGB value
    np.testing.assert_allclose(F[:, 6:9], 0.2 + 0 * F[:, 6:9] + np.array([0, 0.2, 0.4]), atol=1e-12)
    np.testing.assert_allclose(rgb_to_lab(np.array([1.0, 1.0, 1.0])), [100.0, 0.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(rgb_to_lab(np.array([1.0, 0.0, 0.0])), [53.24, 80.09, 67.20], atol=0.02)


def test_feature_sets():
    sets = feature_set_names()
    assert len(sets) == 24 and ("None", "None") not in sets
    assert [FEATURE_COLUMNS[i] for i in feature_set_columns("RGB-M", "Shape")] == [
        "rgb_m_r", "rgb_m_g", "rgb_m_b", "linearity", "planarity", "scattering", "curvature"]  # doc 003: 7 dimensions
    assert len(feature_set_columns("None", "Set")) == 11
    with pytest.raises(ValueError, match="feature set"):
        feature_set_columns("HSV", "None")
