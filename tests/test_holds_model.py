"""Doc 004 hold models (learn/holds): features, loss, network, metrics, the linear baseline's
checkpoint round trip, the augmented dataset, training / evaluation on the sample climbing wall."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from terrainstudio.learn.holds.features import FEATURE_NAMES, hold_features
from terrainstudio.learn.holds.losses import multitask_loss
from terrainstudio.learn.holds.metrics import class_scores, hold_scores
from terrainstudio.learn.holds.networks import HoldNet, LinearHoldModel

torch.set_num_threads(1)


# ----------------------------------------------------------------------------- features
def _brute_features(patch: np.ndarray, tilt: float) -> list[float]:
    """Explicit loops over pixels: doc 004 sec. III-E, 7 features at 10 / 30 / 50 px + the angle."""
    P = patch.shape[0]
    c0 = P // 2 - 1
    centre = (patch[c0, c0] + patch[c0, c0 + 1] + patch[c0 + 1, c0] + patch[c0 + 1, c0 + 1]) / 4
    out = []
    for s in (10, 30, 50):
        a = (P - s) // 2
        vals = [patch[r, c] for r in range(a, a + s) for c in range(a, a + s)]
        mean = sum(vals) / len(vals)
        std = (sum((v - mean) ** 2 for v in vals) / len(vals)) ** 0.5
        sx = [patch[r, c + 1] - patch[r, c] for r in range(a, a + s) for c in range(a, a + s - 1)]
        sy = [patch[r + 1, c] - patch[r, c] for r in range(a, a + s - 1) for c in range(a, a + s)]
        cx = [patch[r, c + 2] - 2 * patch[r, c + 1] + patch[r, c] for r in range(a, a + s) for c in range(a, a + s - 2)]
        cy = [patch[r + 2, c] - 2 * patch[r + 1, c] + patch[r, c] for r in range(a, a + s - 2) for c in range(a, a + s)]
        out += [std, max(vals) - centre, min(vals) - centre, sum(sx) / len(sx), sum(sy) / len(sy),
                sum(cx) / len(cx), sum(cy) / len(cy)]
    return out + [tilt]


def test_features_match_brute_force_loops():
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:60, 0:60].astype(float)
    patches = np.stack([rng.normal(0, 0.05, (60, 60)) + 0.01 * xx - 0.002 * yy,
                        0.001 * (xx - 30) ** 2 + 0.003 * (yy - 29.5) ** 2,
                        -0.2 * np.exp(-((xx - 30) ** 2 + (yy - 30) ** 2) / 50.0)])
    tilt = np.array([0.3, -0.7, 0.0])
    f = hold_features(patches, tilt)
    assert f.shape == (3, 22) and len(FEATURE_NAMES) == 22
    for i in range(3):
        np.testing.assert_allclose(f[i], _brute_features(patches[i], tilt[i]), rtol=1e-10, atol=1e-12)
    # analytic checks on the quadratic bowl: curvature x = 2 * 0.001, y = 2 * 0.003 at every scale
    np.testing.assert_allclose(f[1, [5, 12, 19]], 0.002, atol=1e-12)
    np.testing.assert_allclose(f[1, [6, 13, 20]], 0.006, atol=1e-12)


# ----------------------------------------------------------------------------- loss
def test_loss_equals_hand_computation_of_eq1():
    out = torch.tensor([[0.5, -1.0, 0.6, 0.4, 0.1, 2.5], [-2.0, 0.3, 0.0, 0.0, 0.9, 0.2]], dtype=torch.float64)
    labels = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    targets = torch.tensor([[0.5, 0.5, 0.5, 0.5], [0.5, 0.5, 0.3, 0.9]], dtype=torch.float64)
    sig = lambda v: 1 / (1 + np.exp(-v))  # noqa: E731
    sl1 = lambda d: 0.5 * d * d if abs(d) < 1 else abs(d) - 0.5  # noqa: E731
    # sample 0: foot positive, hand negative; regression on the foot only
    l0 = -np.log(sig(0.5)) - np.log(1 - sig(-1.0)) + (sl1(0.1) + sl1(-0.1))
    # sample 1: foot negative, hand positive (|0.2 - 0.9| = 0.7 < 1; 0.6 < 1)
    l1 = -np.log(1 - sig(-2.0)) - np.log(sig(0.3)) + (sl1(0.6) + sl1(-0.7))
    loss, parts = multitask_loss(out, labels, targets, lam=1.0)
    assert float(loss) == pytest.approx((l0 + l1) / 2, rel=1e-12)
    # lambda scales the regression part only; a weight 3 on positive labels scales their NLL
    loss2, _ = multitask_loss(out, labels, targets, lam=2.0, pos_weight=torch.tensor([3.0, 3.0]))
    c0 = -3 * np.log(sig(0.5)) - np.log(1 - sig(-1.0))
    c1 = -np.log(1 - sig(-2.0)) - 3 * np.log(sig(0.3))
    r = (sl1(0.1) + sl1(-0.1)) + (sl1(0.6) + sl1(-0.7))
    assert float(loss2) == pytest.approx((c0 + c1 + 2 * r) / 2, rel=1e-12)
    # the linear branch of smooth L1 for |d| >= 1
    out[0, 5] = 2.5
    labels2 = torch.tensor([[0.0, 1.0], [0.0, 0.0]], dtype=torch.float64)
    _, p = multitask_loss(out, labels2, targets, lam=1.0)
    assert p["reg"] == pytest.approx((sl1(0.1 - 0.5) + (2.0 - 0.5)) / 2, rel=1e-12)


# ----------------------------------------------------------------------------- network
def test_network_is_the_sec_iii_b_architecture():
    net = HoldNet()
    convs = [m for m in net.features if isinstance(m, torch.nn.Conv2d)]
    pools = [i for i, m in enumerate(net.features) if isinstance(m, torch.nn.MaxPool2d)]
    assert [c.out_channels for c in convs] == [30, 30, 60, 60]
    assert len(pools) == 3 and isinstance(net.features[pools[0] - 2], torch.nn.Conv2d)
    fcs = [m for m in net.fc if isinstance(m, torch.nn.Linear)]
    assert [f.out_features for f in fcs] == [500, 500, 6] and fcs[0].in_features == 60 * 7 * 7 + 3
    torch.manual_seed(0)
    x = torch.randn(2, 2, 60, 60)
    s1, s2 = torch.tensor([[1.0, 0.0, 0.0]] * 2), torch.tensor([[0.7, 0.7, 0.5]] * 2)
    assert not torch.allclose(net(x, s1), net(x, s2))  # the tilt reaches the outputs
    blind = HoldNet(side=False)
    assert torch.equal(blind(x, s1), blind(x, s2))
    i_only = HoldNet(channels=["intensity"])
    x2 = x.clone()
    x2[:, 1] = 5.0
    assert torch.equal(i_only(x, s1), i_only(x2, s1))  # depth never read
    with pytest.raises(ValueError, match="channels"):
        HoldNet(channels=["rgb"])


# ----------------------------------------------------------------------------- metrics
def test_metrics_match_sklearn():
    from sklearn.metrics import balanced_accuracy_score, precision_recall_fscore_support

    rng = np.random.default_rng(1)
    lab = rng.random(500) < 0.1
    prob = np.clip(lab * 0.4 + rng.random(500) * 0.7, 0, 1)
    s = class_scores(prob, lab, 0.5)
    pred = prob >= 0.5
    p, r, f, _ = precision_recall_fscore_support(lab, pred, average="binary", zero_division=0)
    assert (s["precision"], s["recall"], s["f1"]) == pytest.approx((p, r, f), abs=1e-12)
    assert s["balanced_error"] == pytest.approx(1 - balanced_accuracy_score(lab, pred), abs=1e-12)
    assert s["error"] == pytest.approx(np.mean(pred != lab), abs=1e-12)
    # a constant "no hold" answer: error = positive rate, balanced error 0.5, F1 0
    c = class_scores(np.zeros(500), lab)
    assert c["error"] == pytest.approx(lab.mean()) and c["balanced_error"] == 0.5 and c["f1"] == 0
    # regression error in patch px on the labelled positives only
    labels = np.array([[1, 0], [0, 1], [0, 0]])
    coords = np.array([[0.5, 0.5, 0.0, 0.0], [0.0, 0.0, 0.2, 0.2], [0.9, 0.9, 0.9, 0.9]])
    targets = np.array([[0.5, 0.55, 0.5, 0.5], [0.5, 0.5, 0.5, 0.6], [0.5, 0.5, 0.5, 0.5]])
    h = hold_scores(np.zeros((3, 2)), coords, labels, targets, np.array([40, 80, 10]))
    assert h["foot"]["reg_px"] == pytest.approx(0.05 * 60) and h["foot"]["reg_image_px"] == pytest.approx(0.05 * 40)
    assert h["hand"]["reg_px"] == pytest.approx(0.5 * 60)


# ----------------------------------------------------------------------------- linear baseline
def test_linear_baseline_round_trip_gives_sklearn_predictions(tmp_path):
    from sklearn.linear_model import Ridge
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import LinearSVC

    from terrainstudio.learn.checkpoint import ModelCard, load_checkpoint, save_checkpoint
    from terrainstudio.learn.holds.train import fit_linear_model

    rng = np.random.default_rng(2)
    X = rng.normal(size=(400, 22)) * rng.uniform(0.1, 5, 22) + rng.normal(size=22)
    labels = np.stack([X[:, 0] + 0.3 * X[:, 3] > 1.0, X[:, 5] < -0.5], 1).astype(np.uint8)
    targets = np.clip(0.5 + 0.05 * X[:, :4], 0, 1)
    model = fit_linear_model(X, labels, targets, c=0.1)
    scaler = StandardScaler().fit(X)
    Z = scaler.transform(X)
    ref_cls = [LinearSVC(C=0.1, class_weight="balanced", dual=False, max_iter=5000).fit(Z, labels[:, k]).decision_function(Z)
               for k in range(2)]
    ref_reg = [Ridge(alpha=1.0).fit(Z[labels[:, c // 2] > 0], targets[labels[:, c // 2] > 0, c]).predict(Z) for c in range(4)]
    with torch.no_grad():
        out = model(torch.from_numpy(X)).numpy()
    np.testing.assert_allclose(out[:, :2], np.stack(ref_cls, 1), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(out[:, 2:], np.stack(ref_reg, 1), rtol=1e-9, atol=1e-9)
    card = ModelCard(name="svm", task="holds", method="svm", robot="rgbd_camera",
                     architecture={"name": "holds_linear_v1", "kwargs": {"n_features": 22},
                                   "module": "terrainstudio.learn.holds.networks"},
                     input_channels=["depth", "tilt"], data=[], config={}, git_commit=None, metrics={},
                     train_time_s=0.0, n_parameters=0, weights_sha256="", created="")
    save_checkpoint(tmp_path / "svm", model, card)
    assert not any(p.suffix in (".pkl", ".joblib") for p in (tmp_path / "svm").iterdir())
    loaded, _ = load_checkpoint(tmp_path / "svm", task="holds")
    with torch.no_grad():
        assert np.array_equal(loaded(torch.from_numpy(X)).numpy(), out)


def test_linear_model_is_standardised_linear_function():
    m = LinearHoldModel(3)
    sd = m.state_dict()
    sd["mean"][:] = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    sd["scale"][:] = torch.tensor([2.0, 4.0, 1.0], dtype=torch.float64)
    sd["w_cls"][0] = torch.tensor([1.0, 0.0, -1.0], dtype=torch.float64)
    sd["b_cls"][0] = 0.25
    m.load_state_dict(sd)
    out = m(torch.tensor([[3.0, 6.0, 1.0]], dtype=torch.float64))
    assert float(out[0, 0]) == pytest.approx((3 - 1) / 2 - (1 - 3) / 1 + 0.25)


# ----------------------------------------------------------------------------- dataset
def _tiny_images():
    from terrainstudio.learn.holds.dataset import HoldImages

    rng = np.random.default_rng(3)
    n = 4
    return HoldImages(images=rng.uniform(-1, 1, (n, 2, 60, 60)).astype(np.float16),
                      side=np.tile(np.array([[1.0, 0.0, 0.0]], np.float32), (n, 1)),
                      labels=np.array([[1, 0], [0, 1], [0, 0], [1, 1]], np.uint8),
                      targets=np.array([[0.2, 0.3, 0.5, 0.5], [0.5, 0.5, 0.7, 0.1], [0.5] * 4, [0.1, 0.2, 0.3, 0.4]], np.float32),
                      sizes=np.full(n, 40, np.int32), tilt=np.zeros(n, np.float32), image=np.zeros(n, np.int32),
                      info=[{"session": "s", "path": "s", "terrain": "t", "camera": "arm", "m": 0}])


def test_x9_augmentation_on_the_fly():
    from terrainstudio.learn.holds.dataset import HoldTrainDataset

    d = _tiny_images()
    ds = HoldTrainDataset(d, variants=9, seed=5)
    assert len(ds) == 36
    base = d.images.astype(np.float32)
    for i in range(36):
        k, v = divmod(i, 9)
        it = ds[i]
        img, t = it["image"].numpy(), it["target"].numpy()
        src = base[k][:, :, ::-1] if v % 2 else base[k]
        np.testing.assert_array_equal(img[1], src[1])  # depth never jittered
        exp_t = d.targets[k].copy()
        if v % 2:
            exp_t[[0, 2]] = 1 - exp_t[[0, 2]]
        np.testing.assert_allclose(t, exp_t, atol=1e-7)
        assert np.array_equal(it["label"].numpy(), d.labels[k].astype(np.float32))
        if v < 2:
            np.testing.assert_array_equal(img[0], src[0])
        else:  # I' = clip(c I + b) with c in [0.7, 1.3], b in [-0.2, 0.2]: recover c, b by least squares
            m = np.abs(img[0]) < 0.999
            A = np.stack([src[0][m], np.ones(m.sum())], 1)
            c, b = np.linalg.lstsq(A, img[0][m], rcond=None)[0]
            assert 0.7 <= c <= 1.3 and -0.2 <= b <= 0.2
            np.testing.assert_allclose(img[0], np.clip(c * src[0] + b, -1, 1), atol=1e-5)
    sub = HoldTrainDataset(d, variants=9, seed=5, epoch_size=10)
    assert len(sub) == 10
    a = [int(x) for x in sub._items]
    sub.set_epoch(1)
    assert a != [int(x) for x in sub._items] and len(set(a)) == 10


# ----------------------------------------------------------------------------- simulated worlds
def test_hold_worlds_terrain_types():
    from terrainstudio.sessions.simulate.worlds import WORLD_NAMES, make_world

    assert {"holds_wall", "holds_floor", "holds_stairs", "climbing_wall"} <= set(WORLD_NAMES)
    wall = make_world("holds_wall", 0)
    assert len(wall.extra) == 2
    for part in wall.extra:
        assert set(np.unique(part.hold)) == {0, 1, 2, 3}
    east, west = wall.extra
    assert east.vertices[:, 0].max() <= 3.0 + 1e-6 and west.vertices[:, 0].min() >= -3.0 - 1e-6  # faces inwards
    floor = make_world("holds_floor", 0)
    plate = floor.extra[0]
    assert set(np.unique(plate.hold)) == {0, 1}  # the rotated-down wall: footholds only
    assert plate.vertices[:, 2].min() >= 0.0 and np.ptp(plate.vertices[:, 0]) == pytest.approx(6.0, abs=1e-5)
    stairs = make_world("holds_stairs", 0)
    assert stairs.grid.layers["hold"].any() and set(np.unique(stairs.grid.layers["hold"])) == {0, 1}
    lane = stairs.grid.layers["elevation"][stairs.grid.layers["elevation"] < 2.0]  # the wall block is 3 m
    assert lane.max() == pytest.approx(0.9, abs=0.01)
    a, b = make_world("holds_wall", 1), make_world("holds_wall", 1)  # new holds every seed, deterministic
    assert np.array_equal(a.extra[0].vertices, b.extra[0].vertices)
    assert not np.array_equal(a.extra[0].vertices, wall.extra[0].vertices)
    # variety (the textured gym wall): flat coloured marks (class 0, off the holds, mostly without
    # relief), bumps of the wall's own texture (class 0, wall-coloured, hold-sized), every hold coloured
    col, cls = east.color, east.hold
    prot = 3.0 - east.vertices[east.triangles][:, :, 0].min(1)  # protrusion of each triangle
    marks = np.isfinite(col[:, 0]) & (cls == 0)
    assert 0.02 < marks.mean() < 0.5
    assert np.median(prot[marks]) < 1e-6  # flat, except where a mark lies on a texture bump
    texture = ~np.isfinite(col[:, 0]) & (cls == 0) & (prot > 0.004)
    assert 0.1 < texture.sum() / (cls > 0).sum() < 1.0  # texture relief: a sizeable share of the holds' area
    assert prot[texture].max() > 0.05  # as proud as a hold
    assert np.isfinite(col[cls > 0]).all()  # no hold in the wall's colour
    # the tilt sweep's period differs between seeds (not a multiple of the 1 s image period)
    periods = {make_world("holds_wall", s).camera["tilt_period_s"] for s in (0, 1, 100, 101)}
    assert len(periods) == 4 and all(6.3 <= p <= 9.7 and p % 1 != 0 for p in periods)
    assert floor.camera["xyz"][2] > 1.0 and floor.camera["tilt_range_deg"][1] < 0  # the rotated-down wall from afar
    from terrainstudio.sessions.simulate.worlds import climbing_wall

    cw = climbing_wall(0).extra[0]  # the sample climbing wall keeps its look: no marks
    assert not (np.isfinite(cw.color[:, 0]) & (cw.hold == 0)).any()


def test_texture_relief_leaves_the_holds_and_their_classes_unchanged():
    """``relief`` bumps are drawn after the holds: the same hold table, and class 0 only where they rise above."""
    from terrainstudio.sessions.simulate.worlds import _wall_mesh

    plain, holds0 = _wall_mesh(np.random.default_rng(3), 3.0, -2.0, 2.0, 2.5, n_holds=40, shapes=True)
    tex, holds1 = _wall_mesh(np.random.default_rng(3), 3.0, -2.0, 2.0, 2.5, n_holds=40, shapes=True, relief=20)
    assert np.array_equal(holds0, holds1)
    d0 = 3.0 - plain.vertices[:, 0]
    d1 = 3.0 - tex.vertices[:, 0]
    assert np.all(d1 >= d0 - 1e-6) and (d1 > d0 + 0.004).mean() > 0.01  # bumps only add relief
    lost = (plain.hold > 0) & (tex.hold == 0)  # hold area now under a texture bump
    assert not ((plain.hold == 0) & (tex.hold > 0)).any()  # no class appears where there was none
    changed = np.where(tex.hold != plain.hold)[0]
    assert np.array_equal(changed, np.where(lost)[0])
    assert not np.isfinite(tex.color[lost, 0]).any()  # in the wall's colour there


def test_diffuse_light_flattens_the_shading_by_its_share():
    """appearance ``diffuse`` f: the contrast between two surface orientations shrinks by (1 - f);
    f = 1 shades every orientation alike (and no darker than the ambient floor)."""
    from terrainstudio.sessions.simulate.sensors import _appearance

    rng = np.random.default_rng(0)
    n = rng.normal(size=(200, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    L = np.array([0.4, 0.3, 0.85]) / np.linalg.norm([0.4, 0.3, 0.85])
    shade = 0.35 + 0.65 * np.abs(n @ L)
    albedo = rng.uniform(0, 1, (200, 3))
    p, seen = rng.normal(size=(200, 3)), np.ones(200, bool)
    for f in (0.0, 0.5, 0.9, 0.97):
        a, s = _appearance({"diffuse": f} if f else {}, None, p, seen, albedo, shade, L)
        assert np.array_equal(a, albedo)
        np.testing.assert_allclose(s[:, None] - s[None], (1 - f) * (shade[:, None] - shade[None]), atol=1e-12)
    _, s = _appearance({"diffuse": 1.0}, None, p, seen, albedo, shade, L)
    assert np.ptp(s) < 1e-12 and s.min() > 0.35


# ----------------------------------------------------------------------------- CLI on the sample wall
def test_train_and_evaluate_cli_on_sample_wall(tmp_path, repo_root):
    from typer.testing import CliRunner

    from terrainstudio.cli import app

    data = repo_root / "sample_data" / "climbing_wall"
    r = CliRunner()
    res = r.invoke(app, ["train", "holds", "--data", str(data), "--out", str(tmp_path / "m" / "cnn"), "--max-steps", "3",
                         "--epoch-size", "48", "--batch", "16", "--threads", "1", "--no-progress", "--standardize",
                         "--lr-decay", "cosine"])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "m" / "cnn" / "card.json").read_text())["config"]["lr_decay"] == "cosine"
    res = r.invoke(app, ["train", "holds", "--data", str(data), "--out", str(tmp_path / "bad"), "--lr-decay", "cosine"])
    assert res.exit_code == 2 and "needs max_steps" in res.output and not (tmp_path / "bad").exists()
    res = r.invoke(app, ["train", "holds", "--method", "svm", "--data", str(data), "--out", str(tmp_path / "m" / "svm")])
    assert res.exit_code == 0, res.output
    card = json.loads((tmp_path / "m" / "svm" / "card.json").read_text())
    assert card["task"] == "holds" and card["method"] == "svm" and card["extra"]["train_positive_rate"]["foot"] > 0
    assert sorted(p.name for p in (tmp_path / "m" / "svm").iterdir() if p.suffix != ".png") == ["README.md", "card.json", "model.safetensors"]
    res = r.invoke(app, ["evaluate", "holds", str(tmp_path / "m"), "--data", str(data), "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert [m["name"] for m in out["models"]] == ["cnn", "svm"]
    s = out["table_ii"]["svm"]["foot"]
    assert s["tp"] + s["fp"] + s["fn"] + s["tn"] == out["data"]["patches"] > 2000
    assert set(out["table_i"]["svm"]) == {"climbing_wall"}
    from terrainstudio.learn.holds.evaluate import format_text

    text = format_text(out)  # what the command prints without --json
    assert "Table I" in text and "Table II" in text and "svm | climbing_wall" in text
    # the CNN's input standardisation: 1 / each channel's std over the training patches, in the card
    from terrainstudio.learn.holds.dataset import load_hold_images
    from terrainstudio.learn.holds.predict import load_hold_model

    cnn_card = json.loads((tmp_path / "m" / "cnn" / "card.json").read_text())
    scale = cnn_card["architecture"]["kwargs"]["input_scale"]
    from terrainstudio.learn.holds.train import split_images

    all_patches = load_hold_images([str(data)], source="truth")
    train_img = all_patches.images[split_images(all_patches, 5)[0]]  # the training split (every 5th image validates)
    sd = [float(np.std(train_img[:, c].astype(np.float64))) for c in (0, 1)]  # all of them, not the 4,096 drawn
    assert scale[0] == pytest.approx(1 / sd[0], rel=0.03) and scale[1] == pytest.approx(1 / sd[1], rel=0.03)
    assert scale[1] > 10 * scale[0]  # the depth channel is the weak one before standardisation
    net, _ = load_hold_model(tmp_path / "m" / "cnn")
    assert net.input_scale == scale
    # a corrupted checkpoint is a clear error
    w = tmp_path / "m" / "cnn" / "model.safetensors"
    w.write_bytes(w.read_bytes()[:-10] + b"0123456789")
    res = r.invoke(app, ["evaluate", "holds", str(tmp_path / "m" / "cnn"), "--data", str(data)])
    assert res.exit_code == 1 and "corrupted" in res.output


def test_float16_checkpoint_loads_as_float32_with_the_same_outputs(tmp_path):
    from test_holds_model_api import write_tiny_model

    from terrainstudio.learn.holds.predict import load_hold_model
    from terrainstudio.learn.holds.train import halve_checkpoint

    d = write_tiny_model(tmp_path)
    m0, _ = load_hold_model(d)
    size0 = (d / "model.safetensors").stat().st_size
    card = halve_checkpoint(d)
    m1, c1 = load_hold_model(d)
    assert c1.extra["weights_dtype"] == "float16" == card.extra["weights_dtype"]
    assert (d / "model.safetensors").stat().st_size < 0.51 * size0
    assert next(m1.parameters()).dtype == torch.float32
    torch.manual_seed(1)
    x, s = torch.randn(8, 2, 60, 60), torch.randn(8, 3)
    with torch.no_grad():
        np.testing.assert_allclose(m1(x, s).numpy(), m0(x, s).numpy(), atol=1e-3)


def test_input_scale_multiplies_each_channel_first():
    """HoldNet(input_scale=k) on x is the unscaled network on k * x, in training and at inference;
    the factors are no weights (the state dict is the same) and bad factors are refused."""
    from terrainstudio.learn.holds.networks import HoldNet

    torch.manual_seed(0)
    plain, scaled = HoldNet(), HoldNet(input_scale=[2.0, 150.0])
    assert plain.state_dict().keys() == scaled.state_dict().keys()
    scaled.load_state_dict(plain.state_dict())
    x, s = torch.randn(4, 2, 60, 60), torch.randn(4, 3)
    k = torch.tensor([2.0, 150.0]).view(1, 2, 1, 1)
    np.testing.assert_allclose(scaled(x, s).detach().numpy(), plain(x * k, s).detach().numpy(), atol=1e-5)
    with torch.no_grad():  # the inference path (channels-last pooling)
        xc = x.contiguous(memory_format=torch.channels_last)
        np.testing.assert_allclose(scaled(xc, s).numpy(), plain((x * k).contiguous(memory_format=torch.channels_last), s).numpy(), atol=1e-5)
    d_only = HoldNet(channels=["depth"], input_scale=[150.0])
    d_plain = HoldNet(channels=["depth"])
    d_plain.load_state_dict(d_only.state_dict())
    np.testing.assert_allclose(d_only(x, s).detach().numpy(), d_plain(x[:, 1:] * 150.0, s).detach().numpy(), atol=1e-5)
    for bad in ([1.0], [1.0, 0.0], [1.0, -2.0]):
        with pytest.raises(ValueError, match="input_scale"):
            HoldNet(input_scale=bad)


def test_dropout_acts_on_the_hidden_layers_in_training_only():
    """HoldNet(dropout=p): at inference the plain network (same weights, same names); in training
    the hidden fully connected activations are zeroed at rate p and the rest scaled by 1 / (1 - p),
    checked against the layers run by hand with the same random draws; bad rates are refused."""
    import torch.nn.functional as F

    from terrainstudio.learn.holds.networks import HoldNet
    from terrainstudio.learn.holds.train import HoldsOptions

    torch.manual_seed(0)
    plain, drop = HoldNet(), HoldNet(dropout=0.5)
    assert plain.state_dict().keys() == drop.state_dict().keys()
    drop.load_state_dict(plain.state_dict())
    x, s = torch.randn(4, 2, 60, 60), torch.randn(4, 3)
    plain.eval(), drop.eval()
    np.testing.assert_array_equal(drop(x, s).detach().numpy(), plain(x, s).detach().numpy())
    drop.train()
    torch.manual_seed(7)
    out = drop(x, s)
    f = torch.cat([torch.flatten(plain.features(x), 1), s], 1)
    torch.manual_seed(7)
    h1 = F.relu(plain.fc[0](f))
    h1d = F.dropout(h1, 0.5, training=True)
    kept = h1d != 0  # the kept activations are scaled by 1 / (1 - p)
    np.testing.assert_allclose(h1d[kept].detach().numpy(), 2.0 * h1[kept].detach().numpy(), rtol=1e-6)
    h2d = F.dropout(F.relu(plain.fc[2](h1d)), 0.5, training=True)
    np.testing.assert_allclose(out.detach().numpy(), plain.fc[4](h2d).detach().numpy(), atol=1e-5)
    active = h1 != 0
    dropped = float((h1d[active] == 0).float().mean())
    assert 0.4 < dropped < 0.6, dropped  # about half of the active units (of 4 x 500) dropped
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="dropout"):
            HoldNet(dropout=bad)
        with pytest.raises(ValueError, match="dropout"):
            HoldsOptions(dropout=bad)
    assert "dropout" not in HoldsOptions().architecture()["kwargs"]  # the shipped cards' architecture unchanged
    assert HoldsOptions(dropout=0.5).architecture()["kwargs"]["dropout"] == 0.5


# ----------------------------------------------------------------------------- fast prediction path
def _reference_outputs(net, images, side, dtype):
    """The network as written (the input scale, then conv, ReLU, pooling: ``net.features`` in order),
    NCHW, one pass over all patches, in ``dtype``: the path predict_patches took before the fast one."""
    import copy

    ref = copy.deepcopy(net).to(dtype).to(memory_format=torch.contiguous_format).eval()
    with torch.no_grad():
        x = torch.from_numpy(np.asarray(images)).to(dtype)
        x = x[:, ref.index]
        if ref.input_scale is not None:  # the standardisation constants of the card, one per channel
            x = x * torch.tensor(ref.input_scale, dtype=dtype)[None, :, None, None]
        f = torch.flatten(ref.features(x), 1)
        if ref.use_side:
            f = torch.cat([f, torch.from_numpy(np.asarray(side)).to(dtype)], 1)
        return ref.fc(f).double().numpy()


@pytest.mark.parametrize("which", ["random", "shipped"])
def test_fast_prediction_is_the_reference_forward_on_a_fixed_image(which, repo_root):
    from terrainstudio.labels.patches import PatchConfig, extract_patches, propose_regions, side_channels
    from terrainstudio.learn.holds.predict import is_linear, load_hold_model, network_outputs, predict_image
    from terrainstudio.sessions import SessionReader

    if which == "shipped":
        if not (repo_root / "models" / "holds_cnn" / "card.json").is_file():
            pytest.skip("models/holds_cnn not shipped")
        net, card = load_hold_model(repo_root / "models" / "holds_cnn")
    else:
        from types import SimpleNamespace

        torch.manual_seed(3)
        net, card = HoldNet().eval(), SimpleNamespace(architecture={"name": "holds_cnn_v1"})
        with torch.no_grad():  # larger weights than the initial ones, so that the outputs vary between patches
            for p in net.parameters():
                p.mul_(2.0 if p.dim() > 1 else 1.0)
            net.fc[-1].weight.mul_(30.0)
    assert not is_linear(card)
    r = SessionReader(repo_root / "sample_data" / "climbing_wall")
    rgb, depth, tilt = r.image("arm", 0), r.depth("arm", 0), float(r.camera_tilt("arm")[0])
    cfg = PatchConfig()
    prop = propose_regions(depth, cfg)
    patches = extract_patches(rgb, depth, prop, cfg)
    side = np.tile(side_channels(tilt), (len(prop), 1))
    assert len(prop) == 266 and 100 < prop.depth_valid.sum() < 266  # wall and some sky
    o32 = _reference_outputs(net, patches, side, torch.float32)
    o64 = _reference_outputs(net, patches, side, torch.float64)
    pred = predict_image(net, card, rgb, depth, tilt)
    p_ref = np.where(prop.depth_valid[:, None], 1 / (1 + np.exp(-o32[:, :2])), 0.0)
    np.testing.assert_allclose(pred["prob"], p_ref, atol=2e-6, rtol=0)
    p64 = np.where(prop.depth_valid[:, None], 1 / (1 + np.exp(-o64[:, :2])), 0.0)
    np.testing.assert_allclose(pred["prob"], p64, atol=2e-6, rtol=0)
    clear = np.abs(p_ref - 0.5) > 1e-5  # the same holds above the threshold
    assert np.array_equal((pred["prob"] >= 0.5)[clear], (p_ref >= 0.5)[clear])
    s = prop.size[:, None].astype(np.float64)
    v = prop.depth_valid  # the patches the network runs on; the others (sky) sit at their centre
    np.testing.assert_allclose(pred["foot_xy"][v], (prop.origin + o32[:, 2:4] * s)[v], atol=1e-3, rtol=0)
    np.testing.assert_allclose(pred["hand_xy"][v], (prop.origin + o32[:, 4:6] * s)[v], atol=1e-3, rtol=0)
    np.testing.assert_allclose(pred["foot_xy"][~v], (prop.origin + 0.5 * s)[~v])
    if which == "random":
        assert (p_ref[prop.depth_valid].std(0) > 1e-3).all()  # outputs that vary: the comparison means something
    # each patch's outputs do not depend on the chunk it is computed in
    full = network_outputs(net, patches, side, chunk=266).numpy()
    for chunk in (1, 7, 32):
        np.testing.assert_allclose(network_outputs(net, patches, side, chunk=chunk).numpy(), full, atol=1e-5, rtol=0)


def test_pooling_before_relu_is_exact_in_training_too():
    """HoldNet runs max-pooling before the ReLU that precedes it (they commute): outputs and
    gradients equal those of the layers in their written order."""
    import copy

    torch.manual_seed(0)
    net = HoldNet().double()
    assert net._order[:3] == [0, 2, 1] and sorted(net._order) == list(range(len(net.features)))
    ref = copy.deepcopy(net)
    x, s = torch.randn(4, 2, 60, 60, dtype=torch.float64), torch.randn(4, 3, dtype=torch.float64)
    out = net(x, s)
    f = torch.cat([torch.flatten(ref.features(x), 1), s], 1)
    out_ref = ref.fc(f)
    torch.testing.assert_close(out, out_ref, rtol=0, atol=1e-12)
    out.square().sum().backward()
    out_ref.square().sum().backward()
    for (n, a), b in zip(net.named_parameters(), ref.parameters()):
        torch.testing.assert_close(a.grad, b.grad, rtol=0, atol=1e-10, msg=n)


def test_nhwc_pooling_is_max_pool2d():
    from terrainstudio.learn.holds.networks import _max_pool2_nhwc, _nhwc_even

    torch.manual_seed(0)
    pool = torch.nn.MaxPool2d(2)
    for shape in ((3, 30, 60, 60), (2, 5, 4, 6), (1, 60, 14, 14)):
        x = torch.randn(*shape).contiguous(memory_format=torch.channels_last)
        x[0, 0, 0, :2] = 7.0  # a tie
        assert _nhwc_even(x, pool)
        assert torch.equal(_max_pool2_nhwc(x), torch.nn.functional.max_pool2d(x, 2))
    assert not _nhwc_even(torch.randn(1, 60, 15, 15).contiguous(memory_format=torch.channels_last), pool)  # odd: F.max_pool2d
    assert not _nhwc_even(torch.randn(1, 3, 4, 4), pool)  # NCHW memory
