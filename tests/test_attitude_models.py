"""Doc 002 features and regressors (learn/attitude/features.py, regression.py, models.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from terrainstudio.learn.attitude import regression as rg
from terrainstudio.learn.attitude.features import HaarPool, integral_image
from terrainstudio.learn.attitude.models import AttitudeModel
from terrainstudio.learn.attitude.train import AttitudeTrainOptions, train_attitude


def test_integral_image_is_eq_3_1():
    x = np.random.default_rng(0).normal(size=(2, 4, 3))
    ii = integral_image(x)
    for a in range(5):
        for b in range(4):
            np.testing.assert_allclose(ii[:, a, b], x[:, :a, :b].sum((1, 2)), atol=1e-12)


def test_haar_features_equal_direct_sums():
    pool = HaarPool((20, 5))
    assert pool.n_features == 2 * (1500 + 1260) + 2
    rng = np.random.default_rng(1)
    e, v, fl = rng.normal(size=(3, 20, 5)), rng.uniform(size=(3, 20, 5)), rng.normal(size=(3, 2))
    F = pool.compute(e, v, fl)
    for k, name in enumerate(pool.names):
        if name.startswith("flipper"):
            ref = fl[:, 0 if name.endswith("front") else 1]
        else:
            ch, kind, geo = name.split("/")
            a0, b0, h, w = (int(t) for t in geo.replace("a", " ").replace("b", " ").replace("h", " ").replace("w", " ").split())
            x = e if ch == "elevation" else v
            if kind == "pitch":
                ref = x[:, a0 + h : a0 + 2 * h, b0 : b0 + w].sum((1, 2)) - x[:, a0 : a0 + h, b0 : b0 + w].sum((1, 2))
            else:
                ref = x[:, a0 : a0 + h, b0 + w : b0 + 2 * w].sum((1, 2)) - x[:, a0 : a0 + h, b0 : b0 + w].sum((1, 2))
        np.testing.assert_allclose(F[:, k], ref, atol=1e-9, err_msg=name)
    idx = np.array([4861, 7, 3000, 2])
    np.testing.assert_allclose(pool.compute(e, v, fl, index=idx), F[:, idx], atol=1e-12)


def test_linear_is_the_normal_equation():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(200, 6)) * [1, 10, 0.1, 1, 1, 1]
    y = X @ [0.3, -0.02, 4.0, 0, 0, 1] + 0.5 + rng.normal(0, 0.01, 200)
    r = rg.LinearRegressor(eps=1e-12).fit_selected(X, y, [0, 1, 2, 5])
    Z = (X[:, [0, 1, 2, 5]] - X[:, [0, 1, 2, 5]].mean(0)) / X[:, [0, 1, 2, 5]].std(0)
    A = np.concatenate([np.ones((200, 1)), Z], 1)
    theta = np.linalg.lstsq(A, y, rcond=None)[0]
    np.testing.assert_allclose(r.theta, theta, atol=1e-8)
    np.testing.assert_allclose(r.predict(X), A @ theta, atol=1e-8)


def test_pwc_regions_and_fit_match_a_loop():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(300, 3))
    y = np.sin(2 * X[:, 0]) + (X[:, 1] > 0.7) + rng.normal(0, 0.01, 300)
    r = rg.PWCRegressor(eps=1e-3).fit_selected(X, y, [0, 1])
    Z = (X[:, [0, 1]] - X[:, [0, 1]].mean(0)) / X[:, [0, 1]].std(0)
    edges = [-2, -1.5, -1, -0.5, 0, 0.5, 1, 1.5, 2]
    C = np.zeros((300, 20))
    for i in range(300):
        for f in range(2):
            region = sum(Z[i, f] >= e for e in edges)  # (-inf, -2) -> 0, ..., [2, inf) -> 9
            C[i, 10 * f + region] = 1.0
    theta = np.linalg.solve(C.T @ C + 1e-3 / np.var(y) * np.eye(20), C.T @ y)  # eq. 3.9
    np.testing.assert_allclose(r.theta, theta, atol=1e-9)
    np.testing.assert_allclose(r.predict(X), C @ theta, atol=1e-9)
    assert rg.rms(r.predict(X), y) < 0.3 < rg.rms(rg.LinearRegressor().fit_selected(X, y, [0, 1]).predict(X), y)


def test_greedy_linear_selection_is_alg_1_by_brute_force():
    rng = np.random.default_rng(4)
    X = rng.normal(size=(150, 25))
    X[:, 3] += 0.5 * X[:, 7]
    y = 2 * X[:, 3] - X[:, 11] + 0.5 * X[:, 20] + rng.normal(0, 0.05, 150)
    val = np.zeros(150, bool)
    sel, curve = rg.greedy_select("linear", X, y, val, max_features=5, patience=None, eps=1e-12)
    chosen: list[int] = []
    for _ in range(5):  # Alg. 1: the feature whose model (chosen + k) leaves the least residual
        best = min((k for k in range(25) if k not in chosen),
                   key=lambda k: np.sum((rg.LinearRegressor(1e-12).fit_selected(X, y, chosen + [k]).predict(X) - y) ** 2))
        chosen.append(best)
    assert list(sel) == chosen
    assert curve[2] < 0.1 and len(curve) == 5


def test_greedy_pwc_selection_scores_each_candidate_by_its_ridge_fit_to_the_residual():
    """Alg. 1 for PWC: each step takes the feature whose B region constants, fitted to the residual
    with the ridge of eq. 3.9 (lam = eps / var(y)), leave the least squared residual (brute force:
    one ridge solve per candidate), then refits all chosen features and updates the residual."""
    rng = np.random.default_rng(6)
    X = rng.standard_t(2, size=(200, 30))  # heavy tails: sparse outer regions
    y = np.tanh(X[:, 4]) + 0.5 * (X[:, 9] > 1) + rng.normal(0, 0.05, 200)
    val = np.zeros(200, bool)
    eps = 0.2
    sel, _ = rg.greedy_select("pwc", X, y, val, max_features=3, patience=None, eps=eps)
    lam = eps / np.var(y)
    Z = (X - X.mean(0)) / X.std(0)
    chosen: list[int] = []
    r = y - y.mean()
    for _ in range(3):
        def left(k):
            C = np.eye(len(rg.PWC_EDGES) + 1)[rg.pwc_indicators(Z[:, k])]
            theta = np.linalg.solve(C.T @ C + lam * np.eye(C.shape[1]), C.T @ r)
            return np.sum((r - C @ theta) ** 2)
        chosen.append(min((k for k in range(30) if k not in chosen), key=left))
        r = y - rg.PWCRegressor(eps).fit_selected(X, y, chosen).predict(X)
    assert list(sel) == chosen
    assert {4, 9} <= set(chosen)


def test_greedy_stops_on_the_validation_error():
    rng = np.random.default_rng(5)
    X = rng.normal(size=(300, 40))
    y = X[:, 0] + rng.normal(0, 0.1, 300)
    val = np.arange(300) % 4 == 0
    for kind in ("linear", "pwc"):
        sel, curve = rg.greedy_select(kind, X, y, val, max_features=30, patience=3)
        assert sel[0] == 0 and len(curve) < 30 and len(sel) == int(np.argmin(curve)) + 1


def test_gp_predictions_are_sklearns():
    rng = np.random.default_rng(6)
    X = rng.uniform(-2, 2, size=(120, 4))
    y = np.sin(X[:, 0]) + 0.1 * X[:, 2] + rng.normal(0, 0.05, 120)
    g = rg.GPRegressor().fit_selected(X, y, [0, 1, 2])
    Xt = rng.uniform(-2, 2, size=(30, 4))
    Zt = (Xt[:, [0, 1, 2]] - g.mu) / g.sd
    m_sk, s_sk = g._sk.predict(Zt, return_std=True)
    m, s = g.predict(Xt, return_std=True)
    np.testing.assert_allclose(m, m_sk, atol=1e-8)
    # eq. 3.18 (with the noise term; sklearn's WhiteKernel adds it to the diagonal too)
    np.testing.assert_allclose(s, s_sk, rtol=1e-6, atol=1e-9)
    assert g.length[1] > 5 * g.length[0]  # ARD: the irrelevant input gets a long length scale
    back = rg.GPRegressor.from_arrays(g.to_arrays())
    np.testing.assert_array_equal(back.predict(Xt), g.predict(Xt))


@pytest.fixture(scope="module")
def small_model():
    opts = AttitudeTrainOptions(linear_features=8, pwc_features_pitch=8, pwc_features_roll=4, gp_features=6, gp_subset=120)
    return train_attitude(["sample_data/indoor_obstacles"], opts)


def test_model_round_trip_gives_identical_predictions(small_model, tmp_path):
    from terrainstudio.learn.attitude.dataset import attitude_samples
    from terrainstudio.sessions.reader import SessionReader

    out = small_model.save(tmp_path / "att")
    assert sorted(p.name for p in out.iterdir()) == ["README.md", "card.json", "model.safetensors"]
    back = AttitudeModel.load(out)
    s = attitude_samples(SessionReader("sample_data/indoor_obstacles"), 3)
    a, b = small_model.predict_samples(s, with_std=True), back.predict_samples(s, with_std=True)
    assert set(a) == {"linear", "pwc", "gp"}
    for m in a:
        for k in a[m]:
            np.testing.assert_array_equal(a[m][k], b[m][k])
    card = json.loads((out / "card.json").read_text())
    assert card["task"] == "attitude" and card["robot"] == "tracked_flippers"
    assert b"pickle" not in (out / "model.safetensors").read_bytes()[:200]


def test_gp_inputs_are_alg_1s_linear_picks_then_its_pwc_picks(small_model):
    regs = small_model.regressors
    n_haar = small_model.pool.n_haar

    def interleave(a, b):
        return [int(v) for pair in zip(a, b) for v in pair] + [int(v) for v in list(a) + list(b)]

    order = interleave(regs["linear"]["pitch"].selected, regs["linear"]["roll"].selected)
    order += interleave(regs["pwc"]["pitch"].selected, regs["pwc"]["roll"].selected)
    want = list(dict.fromkeys(v for v in order if v < n_haar))[:6] + [n_haar, n_haar + 1]
    for angle in ("pitch", "roll"):
        assert regs["gp"][angle].selected.tolist() == want


def test_table_on_the_same_frames_at_every_distance(small_model, tmp_path):
    from terrainstudio.learn.attitude.dataset import attitude_samples
    from terrainstudio.learn.attitude.evaluate import evaluate_attitude
    from terrainstudio.sessions.reader import SessionReader

    out = small_model.save(tmp_path / "att")
    res = evaluate_attitude([out], ["sample_data/indoor_obstacles"], shifts=(0, 4), physics=False, common_frames=True)
    pooled = evaluate_attitude([out], ["sample_data/indoor_obstacles"], shifts=(0, 4), physics=False)
    r = SessionReader("sample_data/indoor_obstacles")
    s0, s4 = attitude_samples(r, 0), attitude_samples(r, 4)
    common = np.intersect1d(s0.frame, s4.frame)
    assert res["common_frames"] and [row["n"] for row in res["rows"]] == [len(common)] * 2
    assert [row["n"] for row in pooled["rows"]] == [len(s0), len(s4)] and len(common) < len(s0)
    s4c = s4.take(np.flatnonzero(np.isin(s4.frame, common)))
    want = np.degrees(rg.rms(small_model.predict_samples(s4c)["linear"]["pitch"], s4c.pitch))
    assert res["rows"][1]["pitch"]["att/linear"] == pytest.approx(want, rel=1e-9)


def test_load_refuses_changed_weights_and_other_checkpoints(small_model, tmp_path):
    out = small_model.save(tmp_path / "att")
    w = out / "model.safetensors"
    data = bytearray(w.read_bytes())
    data[-1] ^= 1
    w.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="weights_sha256"):
        AttitudeModel.load(out)
    with pytest.raises(ValueError, match="not an attitude model"):
        AttitudeModel.load("models/rigid_r")


def test_train_and_evaluate_commands(tmp_path):
    from typer.testing import CliRunner

    from terrainstudio.cli import app

    run = CliRunner()
    out = tmp_path / "att"
    res = run.invoke(app, ["train", "attitude", "--data", "sample_data/indoor_obstacles", "--out", str(out), "--methods", "linear,pwc",
                           "--linear-features", "6", "--pwc-features-pitch", "6", "--pwc-features-roll", "3"])
    assert res.exit_code == 0, res.output
    res = run.invoke(app, ["evaluate", "attitude", str(out), "--data", "sample_data/indoor_obstacles", "--distances", "0,20", "--json"])
    assert res.exit_code == 0, res.output
    table = json.loads(res.stdout[res.stdout.index("{"):])
    assert table["columns"] == ["att/linear", "att/pwc", "physics"] and [r["distance_cm"] for r in table["rows"]] == [0, 20]
    assert all(0 < r["pitch"]["physics"] < 20 and r["n"] > 100 for r in table["rows"])
    text = run.invoke(app, ["evaluate", "attitude", str(out), "--data", "sample_data/indoor_obstacles", "--distances", "10", "--no-physics",
                            "--write-card"])
    assert "Table 5.1" in text.stdout and "linear" in text.stdout
    card = json.loads((out / "card.json").read_text())
    row = card["metrics"]["table_5_1"]["rows"][0]
    res = run.invoke(app, ["evaluate", "attitude", str(out), "--data", "sample_data/indoor_obstacles", "--distances", "0,10", "--no-physics",
                           "--common-frames", "--write-card"])
    assert res.exit_code == 0 and "the same frames at every distance" in res.stdout, res.output
    card = json.loads((out / "card.json").read_text())
    assert card["metrics"]["table_5_1"]["rows"][0] == row  # the other table stays
    assert len({r["n"] for r in card["metrics"]["table_5_1_common_frames"]["rows"]}) == 1
    readme = (out / "README.md").read_text()
    assert "## Table 5.1 (doc 002), as measured" in readme and "## Table 5.1 on the same frames at every distance" in readme
    assert f"| 10 | {row['n']} | {row['pitch']['att/linear']:.2f} | {row['pitch']['att/pwc']:.2f} |" in readme
    bad = run.invoke(app, ["evaluate", "attitude", str(out), "--data", "sample_data/terrain_patches"])
    assert bad.exit_code == 2 and "tracked robot with flipper modes" in bad.output
    assert run.invoke(app, ["evaluate", "attitude", str(out), "--data", "sample_data/indoor_obstacles", "--distances", "35"]).exit_code == 2
    assert run.invoke(app, ["train", "attitude", "--data", "sample_data/terrain_patches", "--out", str(tmp_path / "x")]).exit_code == 2


def test_selection_on_a_subset_of_the_samples():
    opts = AttitudeTrainOptions(methods=("linear",), linear_features=5, selection_samples=100)
    m = train_attitude(["sample_data/indoor_obstacles"], opts)
    r = m.regressors["linear"]["pitch"]
    assert 1 <= len(r.selected) <= 5 and m.info["n_samples"] > 100
    assert m.info["config"]["train"]["selection_samples"] == 100
