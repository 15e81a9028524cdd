"""Table I learners: against scikit-learn / river's own predictions, and round trips through the
safetensors + JSON checkpoint give identical predictions (no pickles)."""

import numpy as np
import pytest

from terrainstudio.learn.cot.learners import LEARNERS, learner_from_state, make_learner
from terrainstudio.learn.cot.model import CotModel, load_cot_model, save_cot_model


def _data(n=1500, d=5, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d)) * [1, 2, 0.5, 1, 3] + [0, 5, 1, 0, -2]
    y = 0.9 + 0.3 * np.tanh(X[:, 0]) + 0.1 * (X[:, 1] > 5) + rng.normal(0, 0.03, n)
    return X, y


def _fit(kind, X, y):
    m = make_learner(kind, X.mean(0), X.std(0), y.mean(), y.std(), seed=1, **({"y_lo": 0.3, "y_hi": 1.5} if kind == "hoeffding" else {}))
    m.learn_many(X, y)
    m.finish()
    return m


@pytest.mark.parametrize("kind", LEARNERS)
def test_round_trip_identical_predictions(kind):
    X, y = _data()
    m = _fit(kind, X, y)
    back = learner_from_state(m.config(), {k: v.copy() for k, v in m.state().items()})
    Xt, yt = _data(300, seed=5)
    p = m.predict(Xt)
    np.testing.assert_array_equal(back.predict(Xt), p)
    assert np.isfinite(p).all()
    assert np.abs(p - yt).mean() < 0.6 * np.abs(yt - yt.mean()).mean()  # it learned something


def test_against_library_predictions():
    X, y = _data()
    Xt, _ = _data(300, seed=6)
    svr, tree, ht = _fit("svr", X, y), _fit("tree", X, y), _fit("hoeffding", X, y)
    Xs = (Xt - svr.x_mean) / svr.x_std
    np.testing.assert_allclose(svr.predict(Xt), svr.sklearn_model.predict(Xs) * svr.y_std + svr.y_mean, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(tree.predict(Xt), tree.sklearn_model.predict(Xs) * tree.y_std + tree.y_mean)
    assert tree.sklearn_model.get_depth() == 5
    ref = np.array([ht.centres[ht.tree.predict_one(dict(enumerate(x)))] for x in (Xt - ht.x_mean) / ht.x_std])
    np.testing.assert_array_equal(ht.predict(Xt), ref * ht.y_std + ht.y_mean)
    ht._flat = None  # a few rows right after learning take river's own traversal: the same answers
    np.testing.assert_array_equal(ht.predict(Xt[:20]), ref[:20] * ht.y_std + ht.y_mean)
    assert ht.tree.n_nodes > 1


@pytest.mark.parametrize("kind", ["igmn", "hoeffding"])
def test_incremental_learners_keep_learning_after_round_trip(kind):
    X, y = _data(3000)
    a = _fit(kind, X[:1500], y[:1500])
    b = learner_from_state(a.config(), a.state())
    a.learn_many(X[1500:], y[1500:])
    b.learn_many(X[1500:], y[1500:])
    Xt, _ = _data(200, seed=7)
    if kind == "igmn":  # the whole state is stored: the same future
        np.testing.assert_array_equal(a.predict(Xt), b.predict(Xt))
    else:  # the tree restarts its leaves' split statistics: it still learns and predicts
        assert np.isfinite(b.predict(Xt)).all() and b.tree._train_weight_seen_by_model == a.tree._train_weight_seen_by_model


def test_checkpoint_round_trip(tmp_path):
    from terrainstudio.learn.cot.features import feature_set_columns

    rng = np.random.default_rng(3)
    F = rng.normal(size=(800, 23))
    y = 1.0 + 0.2 * F[:, 6] + rng.normal(0, 0.02, 800)
    learners = {}
    for kind in LEARNERS:
        for fs in (("RGB-M", "Shape"), ("None", "Height")):
            X = F[:, feature_set_columns(*fs)]
            learners[(kind, *fs)] = _fit(kind, X, y)
    model = CotModel(learners, {"table": []})
    out = save_cot_model(tmp_path / "cot", model, "cot_test", data=[], config={"robot": "quadruped"}, metrics={}, train_time_s=1.0)
    assert not any(p.suffix in (".pkl", ".pickle", ".joblib") for p in out.iterdir())
    back = load_cot_model(out)
    for key in learners:
        np.testing.assert_array_equal(back.predict(key, F), model.predict(key, F))
    (out / "model.safetensors").write_bytes((out / "model.safetensors").read_bytes()[:-1] + b" ")
    with pytest.raises(ValueError, match="weights_sha256"):
        load_cot_model(out)
