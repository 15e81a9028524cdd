"""IGMN (doc 003): against sklearn's batch GaussianMixture on the same data, and the fast precision
updates against the classic IGMN that keeps covariances and inverts them."""

import math

import numpy as np
import pytest
from sklearn.mixture import GaussianMixture

from terrainstudio.learn.cot.igmn import IGMN


def _blobs(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    centres = np.array([[0.0, 0.0], [6.0, 1.0], [2.0, 7.0]])
    cot = np.array([0.5, 0.9, 1.3])
    k = rng.integers(0, 3, n)
    x = centres[k] + rng.normal(0, 0.5, (n, 2)) @ np.array([[1.0, 0.3], [0.0, 0.8]])
    y = cot[k] + 0.1 * x[:, 0] - 0.1 * centres[k, 0] + rng.normal(0, 0.05, n)
    return np.column_stack([x, y]), k


def test_igmn_matches_batch_gmm():
    Z, _ = _blobs()
    g = IGMN(dim=3, sigma=[1.0, 1.0, 0.3], v_min=100, sp_min=3, max_components=10)
    g.learn_many(Z)
    gmm = GaussianMixture(3, covariance_type="full", random_state=0, n_init=3).fit(Z)
    # the incremental mixture keeps a few early components of negligible weight (they stay above
    # sp_min); the significant ones are the batch GMM's
    big = g.weights > 0.02
    assert big.sum() == 3 and g.weights[big].sum() > 0.97
    order = [int(np.argmin(np.linalg.norm(gmm.means_ - m, axis=1))) for m in g.mu[big]]
    assert sorted(order) == [0, 1, 2]
    np.testing.assert_allclose(g.mu[big], gmm.means_[order], atol=0.1)
    np.testing.assert_allclose(g.weights[big] / g.weights[big].sum(), gmm.weights_[order], atol=0.03)
    np.testing.assert_allclose(g.covariances[big], gmm.covariances_[order], atol=0.08)
    # regression: the GMM's conditional expectation E[y | x] with the batch parameters
    X = Z[:500, :2]
    pred = g.predict(X)
    ref = _gmm_regression(gmm, X)
    assert np.abs(pred - ref).mean() < 0.02
    assert np.abs(pred - Z[:500, 2]).mean() < 0.07


def _gmm_regression(gmm, X):
    out = np.zeros(len(X))
    logp = []
    cond = []
    for w, m, C in zip(gmm.weights_, gmm.means_, gmm.covariances_):
        Cxx, Cyx = C[:2, :2], C[2, :2]
        e = X - m[:2]
        d2 = np.einsum("ma,ab,mb->m", e, np.linalg.inv(Cxx), e)
        logp.append(math.log(w) - 0.5 * (d2 + np.linalg.slogdet(Cxx)[1] + 2 * math.log(2 * math.pi)))
        cond.append(m[2] + e @ np.linalg.solve(Cxx, Cyx))
    logp = np.array(logp)
    post = np.exp(logp - logp.max(0))
    post /= post.sum(0)
    out = (post * np.array(cond)).sum(0)
    return out


def test_fast_updates_equal_classic_igmn():
    """Classic IGMN (covariances, explicit inverse and determinant) as an independent reference."""
    Z, _ = _blobs(400, seed=1)
    g = IGMN(dim=3, sigma=[1.0, 1.0, 0.3], max_components=10)
    mus, covs, sps, vs = [], [], [], []
    s2 = (g.delta * g.sigma) ** 2
    for z in Z:
        g.learn_one(z)
        if not mus:
            mus, covs, sps, vs = [z.copy()], [np.diag(s2)], [1.0], [1.0]
            continue
        d2 = [float((z - m) @ np.linalg.inv(C) @ (z - m)) for m, C in zip(mus, covs)]
        if min(d2) > g.threshold and len(mus) < g.max_components:
            mus.append(z.copy()); covs.append(np.diag(s2)); sps.append(1.0); vs.append(1.0)
        else:
            tot = sum(sps)
            lp = [-0.5 * (d + np.linalg.slogdet(C)[1] + 3 * math.log(2 * math.pi)) + math.log(sp / tot) for d, C, sp in zip(d2, covs, sps)]
            p = np.exp(np.array(lp) - max(lp)); p /= p.sum()
            for j in range(len(mus)):
                vs[j] += 1; sps[j] += p[j]
                w = p[j] / sps[j]
                dmu = w * (z - mus[j]); mus[j] = mus[j] + dmu
                es = z - mus[j]
                covs[j] = (1 - w) * covs[j] + w * np.outer(es, es) - np.outer(dmu, dmu)
        keep = [not (v > g.v_min and sp < g.sp_min) for v, sp in zip(vs, sps)]
        if not all(keep) and any(keep):
            mus, covs, sps, vs = ([a for a, k in zip(lst, keep) if k] for lst in (mus, covs, sps, vs))
    assert g.n_components == len(mus)
    np.testing.assert_allclose(g.mu, np.array(mus), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(g.prec, np.linalg.inv(np.array(covs)), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(g.logdet, np.linalg.slogdet(np.array(covs))[1], atol=1e-8)
    np.testing.assert_allclose(g.sp, sps, rtol=1e-12)


def test_state_round_trip_and_errors():
    Z, _ = _blobs(300, seed=2)
    g = IGMN(dim=3, sigma=[1.0, 1.0, 0.3])
    with pytest.raises(ValueError, match="before any sample"):
        g.predict(Z[:2, :2])
    g.learn_many(Z)
    h = IGMN.from_state(g.config(), {k: v.copy() for k, v in g.state().items()})
    np.testing.assert_array_equal(h.predict(Z[:50, :2]), g.predict(Z[:50, :2]))
    with pytest.raises(ValueError, match="expected"):
        g.predict(Z[:2])
