"""The learners of doc 003 Table I, with explicit (de)serialisers of their fitted parameters (no pickles).

=================  =====================================================  ============================
learner            what                                                    stored as
=================  =====================================================  ============================
``svr``            scikit-learn ``SVR`` (RBF kernel), batch                support vectors, dual
                                                                           coefficients, intercept,
                                                                           gamma
``tree``           scikit-learn ``DecisionTreeRegressor(max_depth=5)``     node arrays (children,
                                                                           feature, threshold, value)
``igmn``           :class:`~.igmn.IGMN` (online)                            means, precisions, log
                                                                           determinants, sp, v
``hoeffding``      river ``HoeffdingTreeClassifier`` on k = 10 CoT         pre-order node arrays
                   classes (online; doc 003: "used with a discrete        (feature, threshold,
                   number of classes")                                      children, class weights)
=================  =====================================================  ============================

Every learner standardises its inputs with the feature means / scales of the training set and
its target with the CoT mean / scale (all stored), so the IGMN's initial covariance is
``delta^2 I`` in standard units. The batch learners (SVR, tree) learn online by keeping a seeded
reservoir of at most ``max_buffer`` samples and refitting every ``refit_every`` new samples (their
cost per sample is the refit amortised); after loading they only predict, as in doc 003, where
only the incremental learners keep learning in the inference phase. The IGMN and the Hoeffding
tree keep learning after a round trip (the tree from its stored leaves, with fresh split
statistics).

Predictions are computed from the stored arrays by vectorised numpy (the tree traversal compares
float32 inputs as scikit-learn does), so a model and its round trip predict identically; tests
also check them against scikit-learn's / river's own predictions.
"""

from __future__ import annotations

import numpy as np

from .igmn import IGMN

__all__ = ["LEARNERS", "INCREMENTAL", "CotLearner", "make_learner", "learner_from_state"]

LEARNERS = ("hoeffding", "igmn", "tree", "svr")
INCREMENTAL = ("hoeffding", "igmn")


class CotLearner:
    """Common part: standardisation, the online interface, state (config JSON + float64 arrays)."""

    kind = ""
    incremental = False

    def __init__(self, x_mean, x_std, y_mean: float, y_std: float, seed: int = 0, **params) -> None:
        self.x_mean = np.asarray(x_mean, np.float64).copy()
        self.x_std = np.where(np.asarray(x_std, np.float64) > 1e-12, np.asarray(x_std, np.float64), 1.0)
        self.y_mean, self.y_std = float(y_mean), float(y_std) if y_std > 1e-12 else 1.0
        self.seed = int(seed)
        self.params = dict(params)
        self.n_learned = 0

    @property
    def dim(self) -> int:
        return len(self.x_mean)

    def _x(self, X) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, np.float64))
        if X.shape[1] != self.dim:
            raise ValueError(f"{self.kind}: expected (M, {self.dim}) features, found {X.shape}")
        return (X - self.x_mean) / self.x_std

    def learn_many(self, X, y) -> None:
        """Learn samples in order (online)."""
        Xs = self._x(X)
        ys = (np.asarray(y, np.float64).reshape(-1) - self.y_mean) / self.y_std
        for x, t in zip(Xs, ys):
            self._learn(x, float(t))
        self.n_learned += len(ys)

    def learn_one(self, x, y: float) -> None:
        self.learn_many(np.asarray(x)[None], [y])

    def finish(self) -> None:
        """End of a training replay (batch learners: a last fit on what they hold)."""

    def predict(self, X) -> np.ndarray:
        """``(M,)`` CoT for features ``X (M, D)`` (NaN before the learner has learned anything)."""
        Xs = self._x(X)
        return self._predict(Xs) * self.y_std + self.y_mean

    # state
    def config(self) -> dict:
        return {"kind": self.kind, "y_mean": self.y_mean, "y_std": self.y_std, "seed": self.seed, "n_learned": self.n_learned,
                "params": self.params, **self._config()}

    def state(self) -> dict[str, np.ndarray]:
        return {"x_mean": self.x_mean, "x_std": self.x_std, **self._state()}

    def _config(self) -> dict:
        return {}

    # to implement
    def _learn(self, x: np.ndarray, y: float) -> None:
        raise NotImplementedError

    def _predict(self, Xs: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _state(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def _load(self, config: dict, state: dict[str, np.ndarray]) -> None:
        raise NotImplementedError


class _BatchLearner(CotLearner):
    """Reservoir of samples, refit every ``refit_every`` new ones."""

    def __init__(self, *a, max_buffer: int = 2000, refit_every: int = 1000, **kw) -> None:
        super().__init__(*a, max_buffer=max_buffer, refit_every=refit_every, **kw)
        self._rng = np.random.default_rng([self.seed, 17])
        self._buf_x = np.zeros((int(max_buffer), self.dim))  # the reservoir (first _n rows filled)
        self._buf_y = np.zeros(int(max_buffer))
        self._n = 0
        self._seen = 0
        self._since_fit = 0
        self.fitted = False

    def _learn(self, x: np.ndarray, y: float) -> None:
        cap = self.params["max_buffer"]
        self._seen += 1
        if self._n < cap:
            self._buf_x[self._n], self._buf_y[self._n] = x, y
            self._n += 1
        else:
            j = int(self._rng.integers(0, self._seen))
            if j < cap:
                self._buf_x[j], self._buf_y[j] = x, y
        self._since_fit += 1
        if self._since_fit >= self.params["refit_every"]:
            self.finish()

    def finish(self) -> None:
        if self._n >= 2:
            self._fit(self._buf_x[: self._n], self._buf_y[: self._n])
            self.fitted = True
        self._since_fit = 0

    def _predict(self, Xs):
        if not self.fitted:
            return np.full(len(Xs), np.nan)
        return self._predict_fitted(Xs)


class SVRLearner(_BatchLearner):
    kind = "svr"

    def _fit(self, X, y):
        from sklearn.svm import SVR

        m = SVR(kernel="rbf", C=float(self.params.get("C", 1.0)), epsilon=float(self.params.get("epsilon", 0.1)), gamma="scale").fit(X, y)
        self.sklearn_model = m
        self.sv = np.asarray(m.support_vectors_, np.float64)
        self.dual = np.asarray(m.dual_coef_[0], np.float64)
        self.intercept = float(m.intercept_[0])
        self.gamma = float(m._gamma)

    def _predict_fitted(self, Xs):
        d2 = (Xs * Xs).sum(1)[:, None] + (self.sv * self.sv).sum(1)[None, :] - 2.0 * Xs @ self.sv.T
        return np.exp(-self.gamma * np.maximum(d2, 0.0)) @ self.dual + self.intercept

    def _state(self):
        if not self.fitted:
            raise ValueError("svr: nothing fitted to store")
        return {"sv": self.sv, "dual": self.dual, "intercept": np.array([self.intercept]), "gamma": np.array([self.gamma])}

    def _load(self, config, state):
        self.sv, self.dual = np.array(state["sv"]), np.array(state["dual"])
        self.intercept, self.gamma = float(state["intercept"][0]), float(state["gamma"][0])
        self.fitted = True


class TreeLearner(_BatchLearner):
    kind = "tree"

    def _fit(self, X, y):
        from sklearn.tree import DecisionTreeRegressor

        m = DecisionTreeRegressor(max_depth=int(self.params.get("max_depth", 5)), random_state=self.seed).fit(X, y)
        self.sklearn_model = m
        t = m.tree_
        self.left = t.children_left.astype(np.int64)
        self.right = t.children_right.astype(np.int64)
        self.feature = t.feature.astype(np.int64)
        self.threshold = t.threshold.astype(np.float64)
        self.value = t.value[:, 0, 0].astype(np.float64)

    def _predict_fitted(self, Xs):
        X32 = Xs.astype(np.float32)  # scikit-learn compares float32 inputs with float64 thresholds
        node = np.zeros(len(X32), np.int64)
        rows = np.arange(len(X32))
        while True:
            inner = self.left[node] >= 0
            if not inner.any():
                break
            f = np.where(inner, self.feature[node], 0)
            go_left = X32[rows, f] <= self.threshold[node]
            node = np.where(inner, np.where(go_left, self.left[node], self.right[node]), node)
        return self.value[node]

    def _state(self):
        if not self.fitted:
            raise ValueError("tree: nothing fitted to store")
        return {"left": self.left.astype(np.float64), "right": self.right.astype(np.float64), "feature": self.feature.astype(np.float64),
                "threshold": self.threshold, "value": self.value}

    def _load(self, config, state):
        self.left, self.right = state["left"].astype(np.int64), state["right"].astype(np.int64)
        self.feature = state["feature"].astype(np.int64)
        self.threshold, self.value = np.array(state["threshold"]), np.array(state["value"])
        self.fitted = True


class IGMNLearner(CotLearner):
    kind = "igmn"
    incremental = True

    def __init__(self, *a, delta: float = 1.0, beta: float = 0.1, v_min: int = 100, sp_min: float = 3.0, max_components: int = 10, **kw):
        super().__init__(*a, delta=delta, beta=beta, v_min=v_min, sp_min=sp_min, max_components=max_components, **kw)
        self.igmn = IGMN(self.dim + 1, np.ones(self.dim + 1), 1, delta, beta, v_min, sp_min, max_components)

    def _learn(self, x, y):
        self.igmn.learn_one(np.append(x, y))

    def _predict(self, Xs):
        if self.igmn.n_components == 0:
            return np.full(len(Xs), np.nan)
        return self.igmn.predict(Xs)

    def _config(self):
        return {"igmn": self.igmn.config()}

    def _state(self):
        return {f"igmn_{k}": v for k, v in self.igmn.state().items()}

    def _load(self, config, state):
        self.igmn = IGMN.from_state(config["igmn"], {k[5:]: v for k, v in state.items() if k.startswith("igmn_")})


class HoeffdingLearner(CotLearner):
    """river's Hoeffding tree on ``n_classes`` CoT bins between ``y_lo`` and ``y_hi`` (predicts the bin centre)."""

    kind = "hoeffding"
    incremental = True

    def __init__(self, *a, y_lo: float = 0.0, y_hi: float = 3.0, n_classes: int = 10, grace_period: int = 50,
                 delta: float = 0.01, tau: float = 0.1, **kw):
        super().__init__(*a, y_lo=y_lo, y_hi=y_hi, n_classes=n_classes, grace_period=grace_period, delta=delta, tau=tau, **kw)
        self.tree = self._new_tree()
        lo = (y_lo - self.y_mean) / self.y_std
        hi = (y_hi - self.y_mean) / self.y_std
        self.edges = np.linspace(lo, hi, n_classes + 1)
        self.centres = 0.5 * (self.edges[:-1] + self.edges[1:])
        self._flat = None

    def _new_tree(self):
        from river.tree import HoeffdingTreeClassifier

        p = self.params
        # memory_estimate_period != 1e6 keeps river's Python nodes (the structure this class stores)
        return HoeffdingTreeClassifier(grace_period=int(p["grace_period"]), delta=float(p["delta"]), tau=float(p["tau"]),
                                       leaf_prediction="mc", memory_estimate_period=999_999)

    def _learn(self, x, y):
        k = int(np.clip(np.searchsorted(self.edges, y, side="right") - 1, 0, len(self.centres) - 1))
        self.tree.learn_one({i: float(v) for i, v in enumerate(x)}, k)
        self._flat = None

    # flat pre-order arrays of the river tree
    def _flatten(self):
        from river.tree.nodes.branch import DTBranch

        nC = len(self.centres)
        feat, thr, left, right, depth, stats = [], [], [], [], [], []

        def visit(node) -> int:
            i = len(feat)
            feat.append(-1); thr.append(0.0); left.append(-1); right.append(-1); depth.append(node.depth)
            w = np.full(nC, np.nan)
            for c, v in node.stats.items():
                w[int(c)] = v
            stats.append(w)
            if isinstance(node, DTBranch):
                feat[i], thr[i] = int(node.feature), float(node.threshold)
                left[i] = visit(node.children[0])
                right[i] = visit(node.children[1])
            return i

        if self.tree._root is not None:
            visit(self.tree._root)
        classes = np.zeros(nC)
        classes[[int(c) for c in self.tree.classes]] = 1.0
        return {"feature": np.array(feat, np.float64), "threshold": np.array(thr, np.float64), "left": np.array(left, np.float64),
                "right": np.array(right, np.float64), "depth": np.array(depth, np.float64),
                "stats": np.array(stats, np.float64).reshape(-1, nC), "classes": classes,
                "weight_seen": np.array([float(self.tree._train_weight_seen_by_model)])}

    def _state(self):
        return {f"ht_{k}": v for k, v in self._flatten().items()}

    def _config(self):
        return {"edges": self.edges.tolist()}

    def _load(self, config, state):
        from river.tree.nodes.branch import NumericBinaryBranch
        from river.tree.nodes.htc_nodes import LeafMajorityClass

        f = {k[3:]: v for k, v in state.items() if k.startswith("ht_")}
        self.tree = self._new_tree()
        t = self.tree
        n_leaves = 0

        def stats_of(i):
            return {c: float(v) for c, v in enumerate(f["stats"][i]) if np.isfinite(v)}

        def build(i):
            nonlocal n_leaves
            if f["feature"][i] < 0:
                n_leaves += 1
                return LeafMajorityClass(stats_of(i), int(f["depth"][i]), t.splitter)
            return NumericBinaryBranch(stats_of(i), int(f["feature"][i]), float(f["threshold"][i]), int(f["depth"][i]),
                                       build(int(f["left"][i])), build(int(f["right"][i])))

        if len(f["feature"]):
            t._root = build(0)
            t._n_active_leaves = n_leaves
        t.classes = {int(c) for c in np.flatnonzero(f["classes"] > 0)}
        t._train_weight_seen_by_model = float(f["weight_seen"][0])
        self._flat = None

    def _predict(self, Xs):
        if self._flat is None and len(Xs) <= 32 and self.tree._root is not None:
            # a few rows right after learning: river's own traversal, cheaper than re-flattening the tree
            idx = [max(p, key=p.get) for p in (self.tree.predict_proba_one(dict(enumerate(x))) for x in Xs)]
            return self.centres[np.asarray(idx, np.int64)]
        if self._flat is None:
            self._flat = self._flatten()
        f = self._flat
        if len(f["feature"]) == 0:
            return np.full(len(Xs), np.nan)
        feat, left, right = f["feature"].astype(np.int64), f["left"].astype(np.int64), f["right"].astype(np.int64)
        node = np.zeros(len(Xs), np.int64)
        rows = np.arange(len(Xs))
        while True:
            inner = feat[node] >= 0
            if not inner.any():
                break
            go_left = Xs[rows, np.where(inner, feat[node], 0)] <= f["threshold"][node]
            node = np.where(inner, np.where(go_left, left[node], right[node]), node)
        w = f["stats"][node]  # (M, C), NaN = class not in the leaf
        total = np.nansum(w, 1, keepdims=True)
        p = np.where(np.isfinite(w), w, 0.0) / np.where(total > 0, total, 1.0)
        p = np.where(f["classes"][None, :] > 0, p, -np.inf)  # river's argmax runs over the classes seen
        return self.centres[np.argmax(p, 1)]


_KINDS = {c.kind: c for c in (SVRLearner, TreeLearner, IGMNLearner, HoeffdingLearner)}


def make_learner(kind: str, x_mean, x_std, y_mean: float, y_std: float, seed: int = 0, **params) -> CotLearner:
    """A fresh learner of ``kind`` (one of :data:`LEARNERS`)."""
    if kind not in _KINDS:
        raise ValueError(f"learner: expected one of {list(LEARNERS)}, found {kind!r}")
    return _KINDS[kind](x_mean, x_std, y_mean, y_std, seed=seed, **params)


def learner_from_state(config: dict, state: dict[str, np.ndarray]) -> CotLearner:
    """Rebuild a learner from :meth:`CotLearner.config` and :meth:`CotLearner.state`."""
    kind = config.get("kind")
    if kind not in _KINDS:
        raise ValueError(f"learner state: expected kind in {list(LEARNERS)}, found {kind!r}")
    m = _KINDS[kind](state["x_mean"], state["x_std"], config["y_mean"], config["y_std"], seed=config["seed"], **config["params"])
    m._load(config, state)
    m.n_learned = int(config.get("n_learned", 0))
    return m
