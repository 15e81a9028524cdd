"""Incremental Gaussian Mixture Network (IGMN), fast variant (doc 003 sec. III-B3; equations in docs/COT.md).

An online Gaussian mixture over the joint vector ``z = [x (inputs), y (target)]`` that sees each
sample once. Per sample (Pinto & Engel's Fast-IGMN, O(K D^2) per sample with precision matrices):

1. squared Mahalanobis distances ``d_j = (z - mu_j)^T L_j (z - mu_j)`` (``L_j = C_j^-1``);
2. if no component is close (``d_j > chi2_{D, 1 - beta}`` for all j) and fewer than
   ``max_components`` exist, **create** ``mu = z``, ``C = diag((delta sigma)^2)``, ``sp = 1``, ``v = 1``;
3. else **update** every component with its posterior ``p(j|z)``: ``v_j += 1``, ``sp_j += p(j|z)``,
   ``w_j = p(j|z) / sp_j``, ``dmu = w_j (z - mu_j)``, ``mu_j += dmu``, ``e* = z - mu_j`` and
   ``C_j <- (1 - w_j) C_j + w_j e* e*^T - dmu dmu^T``, applied to ``L_j`` by two Sherman-Morrison
   rank-one updates and to ``|C_j|`` by the matrix determinant lemma (no inversion);
4. **remove** components older than ``v_min`` whose accumulated posterior ``sp_j < sp_min``.

Recall of the target from the inputs (regression, "prediction from an incomplete input"):
``y = sum_j p(j|x) (mu_y,j - L_yy,j^-1 L_yx,j (x - mu_x,j))`` with ``p(x|j)`` the marginal Gaussian
(precision = the Schur complement ``L_xx - L_xy L_yy^-1 L_yx``, ``|C_xx| = |C| |L_yy|``).

Doc 003's parameters: ``max_components = 10``, ``v_min = 100``, ``sp_min = 3``, ``delta = 1``.
Everything is vectorised over the components; the state is plain arrays (:meth:`IGMN.state` /
:meth:`IGMN.from_state`), so it is stored as safetensors without pickles.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["IGMN"]


class IGMN:
    """Fast incremental Gaussian mixture network.

    Args:
        dim: joint dimension D (inputs + targets).
        sigma: ``(D,)`` data scale per dimension (the initial covariance is ``diag((delta sigma)^2)``).
        n_targets: how many trailing dimensions are targets in :meth:`predict`.
        delta, beta, v_min, sp_min, max_components: see the module docstring.

    Example:
        >>> g = IGMN(dim=3, sigma=np.ones(3))
        >>> for z in samples: g.learn_one(z)          # z = [x0, x1, y]
        >>> y = g.predict(X)                            # X: (M, 2)
    """

    def __init__(self, dim: int, sigma, n_targets: int = 1, delta: float = 1.0, beta: float = 0.1,
                 v_min: int = 100, sp_min: float = 3.0, max_components: int = 10) -> None:
        from scipy.stats import chi2

        self.dim = int(dim)
        self.sigma = np.broadcast_to(np.asarray(sigma, np.float64), (self.dim,)).copy()
        if not (self.sigma > 0).all():
            raise ValueError(f"sigma: expected positive scales, found {self.sigma}")
        self.n_targets = int(n_targets)
        self.delta, self.beta = float(delta), float(beta)
        self.v_min, self.sp_min, self.max_components = int(v_min), float(sp_min), int(max_components)
        self.threshold = float(chi2.ppf(1.0 - self.beta, self.dim))
        D = self.dim
        self.mu = np.zeros((0, D))
        self.prec = np.zeros((0, D, D))
        self.logdet = np.zeros(0)  # log |C_j|
        self.sp = np.zeros(0)
        self.v = np.zeros(0)
        self.n_seen = 0

    # ------------------------------------------------------------------ state
    @property
    def n_components(self) -> int:
        return len(self.sp)

    @property
    def weights(self) -> np.ndarray:
        """``(K,)`` mixing weights ``p(j) = sp_j / sum sp``."""
        return self.sp / self.sp.sum() if len(self.sp) else self.sp

    @property
    def covariances(self) -> np.ndarray:
        """``(K, D, D)`` covariance matrices (inverted precisions; for inspection and tests)."""
        return np.linalg.inv(self.prec) if len(self.sp) else self.prec

    def config(self) -> dict:
        return {"dim": self.dim, "n_targets": self.n_targets, "delta": self.delta, "beta": self.beta,
                "v_min": self.v_min, "sp_min": self.sp_min, "max_components": self.max_components}

    def state(self) -> dict[str, np.ndarray]:
        """Every fitted array (float64), for safetensors."""
        return {"sigma": self.sigma, "mu": self.mu, "prec": self.prec, "logdet": self.logdet, "sp": self.sp, "v": self.v,
                "n_seen": np.array([self.n_seen], np.float64)}

    @classmethod
    def from_state(cls, config: dict, state: dict[str, np.ndarray]) -> IGMN:
        g = cls(sigma=state["sigma"], **config)
        g.mu, g.prec, g.logdet = np.array(state["mu"]), np.array(state["prec"]), np.array(state["logdet"])
        g.sp, g.v = np.array(state["sp"]), np.array(state["v"])
        g.n_seen = int(state["n_seen"][0])
        return g

    # ------------------------------------------------------------------ learning
    def _create(self, z: np.ndarray) -> None:
        s2 = (self.delta * self.sigma) ** 2
        self.mu = np.concatenate([self.mu, z[None]])
        self.prec = np.concatenate([self.prec, np.diag(1.0 / s2)[None]])
        self.logdet = np.append(self.logdet, np.log(s2).sum())
        self.sp = np.append(self.sp, 1.0)
        self.v = np.append(self.v, 1.0)

    def learn_one(self, z) -> None:
        """Learn one joint sample ``z (D,)``."""
        z = np.asarray(z, np.float64)
        self.n_seen += 1
        K = self.n_components
        if K == 0:
            self._create(z)
            return
        e = z - self.mu  # (K, D)
        d2 = ((self.prec @ e[:, :, None])[:, :, 0] * e).sum(1)
        if d2.min() > self.threshold and K < self.max_components:
            self._create(z)
        else:
            self._update(z, d2)
        self._remove()

    def learn_many(self, Z) -> None:
        """Learn the rows of ``Z (N, D)`` one after the other."""
        for z in np.asarray(Z, np.float64):
            self.learn_one(z)

    def _update(self, z: np.ndarray, d2: np.ndarray) -> None:
        D = self.dim
        logp = -0.5 * (d2 + self.logdet + D * math.log(2 * math.pi)) + np.log(self.weights)
        post = np.exp(logp - logp.max())
        post /= post.sum()
        self.v += 1.0
        self.sp += post
        w = post / self.sp  # (K,)
        dmu = w[:, None] * (z - self.mu)
        self.mu = self.mu + dmu
        es = z - self.mu  # e*
        # C' = (1 - w) C + w e* e*^T - dmu dmu^T, on the precision L = C^-1:
        # step 1: A = (1 - w) C + w e* e*^T  ->  L_A = L / (1 - w) - c (L e*)(L e*)^T
        one_w = 1.0 - w
        L = self.prec
        Le = (L @ es[:, :, None])[:, :, 0]
        q = (es * Le).sum(1)
        r = w / one_w
        LA = L / one_w[:, None, None] - (r / one_w / (1.0 + r * q))[:, None, None] * (Le[:, :, None] * Le[:, None, :])
        # step 2: C' = A - dmu dmu^T  ->  L' = L_A + (L_A dmu)(L_A dmu)^T / (1 - dmu^T L_A dmu)
        Ld = (LA @ dmu[:, :, None])[:, :, 0]
        s = 1.0 - (dmu * Ld).sum(1)
        with np.errstate(divide="ignore", invalid="ignore"):
            prec = LA + (Ld[:, :, None] * Ld[:, None, :]) / s[:, None, None]
            # determinant lemma: |A| = (1 - w)^D |C| (1 + r q), |C'| = |A| (1 - dmu^T L_A dmu)
            logdet = self.logdet + D * np.log(one_w) + np.log1p(r * q) + np.log(s)
        bad = ~((s > 1e-12) & (one_w > 1e-12) & np.isfinite(logdet) & np.isfinite(prec).all((1, 2)))
        if bad.any():  # a degenerate rank-one step (w -> 1): update these covariances explicitly
            C = np.linalg.inv(L[bad])
            Cn = one_w[bad, None, None] * C + w[bad, None, None] * (es[bad, :, None] * es[bad, None, :]) - dmu[bad, :, None] * dmu[bad, None, :]
            Cn = Cn + 1e-12 * np.eye(D)
            prec[bad] = np.linalg.inv(Cn)
            logdet[bad] = np.linalg.slogdet(Cn)[1]
        self.prec = 0.5 * (prec + np.transpose(prec, (0, 2, 1)))
        self.logdet = logdet

    def _remove(self) -> None:
        keep = ~((self.v > self.v_min) & (self.sp < self.sp_min))
        if not keep.all() and keep.any():
            self.mu, self.prec, self.logdet = self.mu[keep], self.prec[keep], self.logdet[keep]
            self.sp, self.v = self.sp[keep], self.v[keep]

    # ------------------------------------------------------------------ recall
    def predict(self, X) -> np.ndarray:
        """Targets from inputs: ``X (M, D - T)`` -> ``(M,)`` (T = 1) or ``(M, T)``."""
        X = np.atleast_2d(np.asarray(X, np.float64))
        T = self.n_targets
        a = self.dim - T
        if X.shape[1] != a:
            raise ValueError(f"X: expected (M, {a}) inputs, found {X.shape}")
        if self.n_components == 0:
            raise ValueError("IGMN: predict before any sample was learned")
        L = self.prec
        Lxx, Lxy, Lyy = L[:, :a, :a], L[:, :a, a:], L[:, a:, a:]
        Lyy_inv = np.linalg.inv(Lyy)
        Lyy_inv_Lyx = np.einsum("kij,kaj->kia", Lyy_inv, Lxy)  # (K, T, a)
        Pm = Lxx - np.einsum("kai,kib->kab", Lxy, Lyy_inv_Lyx)  # marginal precision of x
        logdet_xx = self.logdet + np.linalg.slogdet(Lyy)[1]
        ex = X[None, :, :] - self.mu[:, None, :a]  # (K, M, a)
        d2 = np.einsum("kma,kab,kmb->km", ex, Pm, ex)
        logp = -0.5 * (d2 + logdet_xx[:, None] + a * math.log(2 * math.pi)) + np.log(self.weights)[:, None]
        post = np.exp(logp - logp.max(0, keepdims=True))
        post /= post.sum(0, keepdims=True)
        yj = self.mu[:, None, a:] - np.einsum("kta,kma->kmt", Lyy_inv_Lyx, ex)  # (K, M, T)
        y = np.einsum("km,kmt->mt", post, yj)
        return y[:, 0] if T == 1 else y
