"""Regression of roll and pitch from Haar features (doc 002 sec. 3.2.2, 3.3, 4.1.2).

* :func:`greedy_select` -- Alg. 1: features are added one at a time, each time the one whose
  model fits the current residual best; the residual is updated with the refitted model; it stops
  when the validation error has not decreased for ``patience`` additions (or at ``max_features``)
  and keeps the prefix with the lowest validation error.
* :class:`LinearRegressor` -- eq. 3.2 with the regularised normal equation 3.5,
  ``Theta = (eps / cov(y) I + X^T X)^-1 X^T y`` on standardised features plus ``x_0 = 1``.
* :class:`PWCRegressor` -- eq. 3.6-3.9: per selected (standardised) feature B = 10 constant
  regions, equal width 0.5 between -2 and 2 plus the two border regions (doc 002 sec. 4.1.2), the
  ``m x B n`` indicator matrix and the regularised pseudo-inverse 3.9.
* :class:`GPRegressor` -- eq. 3.13-3.18: squared-exponential kernel with ARD length scales plus a
  noise term, hyperparameters by maximising the log marginal likelihood 3.21. Fitting uses
  scikit-learn's ``GaussianProcessRegressor`` (maintained, CPU-only, exact GP with analytic
  gradients of 3.21 and L-BFGS restarts, no extra dependency: scikit-learn is already one); the
  fitted parameters are then held as plain arrays and predictions are computed here (eq. 3.17,
  3.18), so a stored model needs no pickle.

Every regressor has ``fit(X, y, ...)``, ``predict(X)`` and ``to_arrays() / from_arrays()`` for
safetensors storage (``models.py``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["greedy_select", "LinearRegressor", "PWCRegressor", "GPRegressor", "pwc_indicators", "rms"]

PWC_EDGES = np.arange(-2.0, 2.0 + 1e-9, 0.5)  # 9 breakpoints -> 10 regions


def rms(a: np.ndarray, b: np.ndarray) -> float:
    """Eq. 3.22."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.sqrt(np.mean((a - b) ** 2))) if len(a) else float("nan")


def _standardise_params(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mu = X.mean(0)
    sd = X.std(0)
    sd = np.where(sd > 1e-12, sd, 1.0)
    return mu, sd


def _ridge(A: np.ndarray, y: np.ndarray, eps: float) -> np.ndarray:
    """``(eps / var(y) I + A^T A)^-1 A^T y`` (eq. 3.5 / 3.9)."""
    vy = float(np.var(y)) or 1.0
    G = A.T @ A
    G[np.diag_indices_from(G)] += eps / vy
    return np.linalg.solve(G, A.T @ y)


def pwc_indicators(Z: np.ndarray) -> np.ndarray:
    """Region index ``(m, n)`` int in 0..9 of standardised features (eq. 3.6's ``C`` one-hot)."""
    return np.searchsorted(PWC_EDGES, Z, side="right")


def _pwc_design(Z: np.ndarray) -> np.ndarray:
    m, n = Z.shape
    B = len(PWC_EDGES) + 1
    C = np.zeros((m, B * n))
    C[np.arange(m)[:, None], pwc_indicators(Z) + B * np.arange(n)[None]] = 1.0
    return C


class _SelectedFeatureRegressor:
    """A regressor on selected, standardised columns of the feature pool; ``_design`` differs."""

    kind = ""

    def __init__(self, eps: float = 1e-3) -> None:
        self.eps = float(eps)
        self.selected = np.zeros(0, np.int64)
        self.mu = self.sd = self.theta = np.zeros(0)

    def _design(self, Z: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def fit_selected(self, X: np.ndarray, y: np.ndarray, selected):
        """Fit on the columns ``selected`` of the full feature matrix ``X`` ``(m, F)``."""
        self.selected = np.asarray(selected, np.int64)
        Xs = np.asarray(X)[:, self.selected].astype(np.float64)
        self.mu, self.sd = _standardise_params(Xs)
        self.theta = _ridge(self._design((Xs - self.mu) / self.sd), np.asarray(y, np.float64), self.eps)
        return self

    def predict_selected(self, Xs: np.ndarray) -> np.ndarray:
        """Predict from the selected columns only, ``(B, len(selected))``."""
        return self._predict_z((np.asarray(Xs, np.float64) - self.mu) / self.sd)

    def _predict_z(self, Z: np.ndarray) -> np.ndarray:
        return self._design(Z) @ self.theta

    def predict(self, X: np.ndarray) -> np.ndarray:
        return self.predict_selected(np.asarray(X)[:, self.selected])

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"selected": self.selected, "mu": self.mu, "sd": self.sd, "theta": self.theta, "eps": np.array([self.eps])}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]):
        r = cls(float(np.asarray(a["eps"])[0]))
        r.selected = np.asarray(a["selected"]).astype(np.int64)
        r.mu, r.sd, r.theta = (np.asarray(a[k], np.float64) for k in ("mu", "sd", "theta"))
        return r


class LinearRegressor(_SelectedFeatureRegressor):
    """Eq. 3.2 / 3.5 on standardised features (x_0 = 1 added)."""

    kind = "linear"

    def _design(self, Z: np.ndarray) -> np.ndarray:
        return np.concatenate([np.ones((len(Z), 1)), Z], 1)


class PWCRegressor(_SelectedFeatureRegressor):
    """Eq. 3.6-3.9: B = 10 constant regions per standardised selected feature."""

    kind = "pwc"

    def _design(self, Z: np.ndarray) -> np.ndarray:
        return _pwc_design(Z)

    def _predict_z(self, Z: np.ndarray) -> np.ndarray:  # a gather instead of the one-hot product
        B = len(PWC_EDGES) + 1
        return self.theta[pwc_indicators(Z) + B * np.arange(Z.shape[1])[None]].sum(1)


def greedy_select(
    kind: str,
    X: np.ndarray,
    y: np.ndarray,
    val: np.ndarray,
    max_features: int = 30,
    patience: int | None = 5,
    eps: float = 1e-3,
    candidates=None,
) -> tuple[np.ndarray, list[float]]:
    """Alg. 1 greedy feature selection for the ``"linear"`` or ``"pwc"`` model.

    Args:
        X: ``(m, F)`` features of all samples; y: ``(m,)`` targets; val: ``(m,)`` bool, the
            validation samples (the rest train).
        candidates: feature indices of the pool (default all).
        patience: stop after this many additions without a lower validation error and keep the
            best prefix; ``None``: add ``max_features`` and keep them all.

    Returns:
        ``(selected, val_curve)``: the chosen prefix (indices into X's columns) and the validation
        RMS after each addition.

    Each step picks ``argmin_k sum_i (h_k(X_k^i) - dy^i)^2`` over the pool, ``h_k`` the
    least-squares fit of the model kind on feature ``k`` alone to the residual ``dy`` (for the
    linear kind orthogonalised against the chosen features, which makes it exactly the best
    linear model of the chosen features plus ``k``), then refits the model on the chosen features
    and sets ``dy = y - h(X)``.
    """
    if kind not in ("linear", "pwc"):
        raise ValueError(f"kind: expected 'linear' or 'pwc', found {kind!r}")
    X = np.asarray(X)
    y = np.asarray(y, np.float64)
    tr = ~np.asarray(val, bool)
    cand = np.arange(X.shape[1]) if candidates is None else np.asarray(candidates, np.int64)
    Xt = X[tr][:, cand]  # copied once; each step then refits and predicts on the chosen columns only
    Xv = X[~tr][:, cand] if (~tr).any() else None
    mu, sd = _standardise_params(Xt)
    Zt = ((Xt - mu) / sd).astype(np.float32)
    yt = y[tr]
    m = len(yt)
    model = LinearRegressor(eps) if kind == "linear" else PWCRegressor(eps)
    chosen: list[int] = []
    curve: list[float] = []
    best, best_n = np.inf, 0
    avail = np.ones(len(cand), bool)
    r = yt - yt.mean()
    if kind == "linear":
        Zp = Zt - Zt.mean(0)  # orthogonal to the constant x_0
    else:
        B = len(PWC_EDGES) + 1
        from scipy import sparse

        bins = (pwc_indicators(Zt) + B * np.arange(len(cand))[None]).astype(np.int32).ravel()
        onehot = sparse.csr_matrix(
            (np.ones(len(bins), np.float32), bins, np.arange(0, len(bins) + 1, len(cand))), shape=(m, B * len(cand))
        ).T.tocsr()  # (B F, m): region indicators of every candidate
        del bins
        nb = np.asarray(onehot.sum(1)).ravel().astype(np.float64)
        lam = eps / (float(np.var(yt)) or 1.0)
    for _ in range(min(max_features, len(cand))):
        if kind == "linear":
            num = (Zp.T @ r.astype(np.float32)).astype(np.float64)
            den = np.einsum("ij,ij->j", Zp, Zp).astype(np.float64)
            score = np.where((den > 1e-6 * m) & avail, num * num / np.maximum(den, 1e-30), -np.inf)
        else:
            S = onehot @ r
            # the candidate's B region constants fitted to the residual with the ridge of eq. 3.9
            # (theta_b = S_b / (n_b + lam)): the squared residual falls by S_b^2 / (n_b + lam) * (1 + lam / (n_b + lam));
            # with lam = 0 that is S_b^2 / n_b, and a region of a few samples cannot win on them alone
            den = nb + lam
            red = np.where(nb > 0, S * S / den * (1.0 + lam / den), 0.0).reshape(len(cand), B).sum(1)
            score = np.where(avail, red, -np.inf)
        k = int(np.argmax(score))
        if not np.isfinite(score[k]):
            break
        avail[k] = False
        chosen.append(k)
        model.fit_selected(Xt, yt, chosen)
        r = yt - model.predict(Xt)
        if kind == "linear":
            q = Zp[:, k].astype(np.float64)
            q = (q / np.linalg.norm(q)).astype(np.float32)
            Zp -= np.outer(q, q @ Zp)
        v = rms(model.predict(Xv), y[~tr]) if Xv is not None else rms(model.predict(Xt), yt)
        curve.append(v)
        if v < best - 1e-12:
            best, best_n = v, len(chosen)
        elif patience is not None and len(chosen) - best_n >= patience:
            break
    if patience is None:  # no stopping rule: all max_features, in the order chosen
        return cand[chosen], curve
    return cand[chosen[: max(best_n, 1)]], curve


class GPRegressor:
    """Exact GP, squared-exponential ARD kernel + noise (eq. 3.13-3.18), on standardised inputs.

    ``k(x, x') = s_f^2 exp(-1/2 sum_d ((x_d - x'_d) / l_d)^2)``, noise ``s_n^2``; targets centred
    and scaled (``y_mean``, ``y_std``). Fitted with scikit-learn, predicted here from
    ``X_train``, ``alpha`` and the hyperparameters.
    """

    kind = "gp"

    def __init__(self) -> None:
        self.selected = np.zeros(0, np.int64)
        self.mu = self.sd = np.zeros(0)
        self.X_train = np.zeros((0, 0))
        self.alpha = np.zeros(0)
        self.length = np.zeros(0)
        self.signal_var = 1.0
        self.noise_var = 1e-2
        self.y_mean = 0.0
        self.y_std = 1.0
        self._L = None

    def fit_selected(self, X: np.ndarray, y: np.ndarray, selected, n_restarts: int = 0, seed: int = 0,
                     noise_floor: float = 1e-5) -> "GPRegressor":
        """Fit on the columns ``selected`` of ``X``; ``noise_floor``: the smallest noise variance
        (a fraction of the target variance) the likelihood may choose."""
        from sklearn.gaussian_process import GaussianProcessRegressor
        from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

        self.selected = np.asarray(selected, np.int64)
        Xs = np.asarray(X)[:, self.selected].astype(np.float64)
        self.mu, self.sd = _standardise_params(Xs)
        Z = (Xs - self.mu) / self.sd
        d = Z.shape[1]
        kernel = ConstantKernel(1.0, (1e-3, 1e3)) * RBF(np.full(d, 3.0), (1e-2, 1e4)) + WhiteKernel(max(0.05, noise_floor), (noise_floor, 1.0))
        gp = GaussianProcessRegressor(kernel, normalize_y=True, n_restarts_optimizer=n_restarts, random_state=seed)
        gp.fit(Z, np.asarray(y, np.float64))
        k = gp.kernel_
        self.signal_var = float(k.k1.k1.constant_value)
        self.length = np.atleast_1d(np.asarray(k.k1.k2.length_scale, np.float64)).copy()
        self.noise_var = float(k.k2.noise_level)
        self.X_train = Z.copy()
        self.alpha = np.asarray(gp.alpha_, np.float64).ravel().copy()
        self.y_mean = float(np.ravel(gp._y_train_mean)[0])
        self.y_std = float(np.ravel(gp._y_train_std)[0])
        self.log_marginal_likelihood = float(gp.log_marginal_likelihood_value_)
        self._sk = gp
        self._L = None
        return self

    def _k(self, A: np.ndarray, B: np.ndarray) -> np.ndarray:
        a, b = A / self.length, B / self.length
        d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2.0 * a @ b.T
        return self.signal_var * np.exp(-0.5 * np.maximum(d2, 0.0))

    def predict_selected(self, Xs: np.ndarray, return_std: bool = False):
        Z = (np.asarray(Xs, np.float64) - self.mu) / self.sd
        Ks = self._k(Z, self.X_train)
        mean = (Ks @ self.alpha) * self.y_std + self.y_mean  # eq. 3.17
        if not return_std:
            return mean
        if self._L is None:
            K = self._k(self.X_train, self.X_train)
            K[np.diag_indices_from(K)] += self.noise_var
            self._L = np.linalg.cholesky(K)
        from scipy.linalg import solve_triangular

        v = solve_triangular(self._L, Ks.T, lower=True)
        var = self.signal_var - (v * v).sum(0) + self.noise_var  # eq. 3.18
        return mean, np.sqrt(np.maximum(var, 0.0)) * self.y_std

    def predict(self, X: np.ndarray, return_std: bool = False):
        return self.predict_selected(np.asarray(X)[:, self.selected], return_std)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {
            "selected": self.selected,
            "mu": self.mu,
            "sd": self.sd,
            "X_train": self.X_train,
            "alpha": self.alpha,
            "length": self.length,
            "scalars": np.array([self.signal_var, self.noise_var, self.y_mean, self.y_std]),
        }

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> "GPRegressor":
        r = cls()
        r.selected = np.asarray(a["selected"]).astype(np.int64)
        r.mu, r.sd, r.X_train, r.alpha, r.length = (np.asarray(a[k], np.float64) for k in ("mu", "sd", "X_train", "alpha", "length"))
        r.signal_var, r.noise_var, r.y_mean, r.y_std = (float(v) for v in a["scalars"])
        return r
