"""Issue 16 points 2-3: the doc 001 network, its losses, augmentation, training, checkpoint and
evaluation (eq. 2 against torch's GaussianNLLLoss, the mean per-class accuracy against scikit-learn,
a short training run on a simulated run evaluated against the true class images)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from terrainstudio.learn.terrain.dataset import augment_pair
from terrainstudio.learn.terrain.networks import ARCH, TerrainERFNet
from terrainstudio.learn.terrain.train import gaussian_nll, mean_class_accuracy


def test_gaussian_nll_is_eq2_and_torchs():
    g = torch.Generator().manual_seed(0)
    m = torch.randn(4, 10, 12, generator=g)
    ls = 0.3 * torch.randn(4, 10, 12, generator=g)
    t = torch.randn(4, 10, 12, generator=g)
    t[:, :3] = float("nan")  # unlabelled pixels are ignored
    ok = torch.isfinite(t)
    ref = torch.nn.GaussianNLLLoss(eps=0.0)(m[ok], t[ok], torch.exp(2 * ls[ok]))  # 0.5 (log var + d^2 / var)
    np.testing.assert_allclose(float(gaussian_nll(m, ls, t)), float(ref), rtol=1e-6)
    assert float(gaussian_nll(m, ls, torch.full_like(t, float("nan")))) == 0.0


def test_mean_class_accuracy_matches_sklearn():
    from sklearn.metrics import balanced_accuracy_score, confusion_matrix

    rng = np.random.default_rng(0)
    y = rng.integers(0, 5, 3000)
    p = np.where(rng.random(3000) < 0.7, y, rng.integers(0, 5, 3000))
    conf = confusion_matrix(y, p, labels=range(5))
    mean, per = mean_class_accuracy(conf)
    np.testing.assert_allclose(mean, balanced_accuracy_score(y, p))
    np.testing.assert_allclose(per, np.diag(conf) / conf.sum(1))


@pytest.mark.parametrize("hw", [(120, 160), (121, 163), (96, 128)])
def test_network_shapes_and_registry(hw):
    from terrainstudio.learn.checkpoint import build_model

    torch.manual_seed(0)
    net = build_model({"name": ARCH, "kwargs": {"n_classes": 4, "widths": [8, 16, 24], "n_mid": 1, "dilations": [2, 4]}})
    assert isinstance(net, TerrainERFNet)
    out = net(torch.rand(2, 3, *hw))
    assert out["logits"].shape == (2, 4) + hw
    assert out["score"].shape == (2,) + hw and out["log_sigma"].shape == (2,) + hw
    # the two skip blocks concatenate encoder and decoder tensors
    assert net.skip1.nb.c1.in_channels == 16 and net.skip2.nb.c1.in_channels == 32


def test_augmentation_moves_images_and_labels_together():
    g = torch.Generator().manual_seed(1)
    B, H, W = 4, 60, 80
    cls = torch.zeros(B, H, W, dtype=torch.long)
    cls[:, :, 40:] = 1
    cls[:, 30:, :] = 2
    rgb = (cls.float() / 2.0)[:, None].repeat(1, 3, 1, 1)
    score = cls.float() * 10
    a, b, c, s = augment_pair(rgb, cls, score, g, (48, 64), jitter=False)
    torch.testing.assert_close(a, b)
    inside = c >= 0
    assert inside.float().mean() > 0.9
    # away from the class borders the image value still encodes the label
    img_cls = (a[:, 0] * 2).round().long()
    agree = (img_cls == c)[inside].float().mean()
    assert agree > 0.97
    torch.testing.assert_close(s[inside], c[inside].float() * 10)
    # with colour jitter the two views differ in colour only
    a, b, c2, _ = augment_pair(rgb, cls, score, torch.Generator().manual_seed(1), (48, 64))
    torch.testing.assert_close(c2, c)
    assert not torch.allclose(a, b)
    # illumination randomisation: labels unchanged, colours in range
    a, b, c3, _ = augment_pair(rgb, cls, score, torch.Generator().manual_seed(1), (48, 64), lighting=True)
    torch.testing.assert_close(c3, c)
    assert float(a.min()) >= 0 and float(a.max()) <= 1 and not torch.allclose(a, b)


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    from terrainstudio.learn.terrain.dataset import prepare_weak_labels
    from terrainstudio.sessions.simulate.run import SimConfig, simulate

    d = tmp_path_factory.mktemp("terrain_model")
    out = []
    for seed, dur in ((104, 60.0), (105, 40.0)):
        cfg = SimConfig(world="terrain_classes", seed=seed, duration_s=dur, rate_hz=100.0, features=False,
                        keyframe_interval_s=30.0, camera_rate_hz=2.0, image_width=96, image_height=72)
        p = simulate(cfg, d).path
        prepare_weak_labels(p)
        out.append(p)
    return out


@pytest.mark.slow
def test_training_from_weak_labels_learns_and_round_trips(tiny_runs, tmp_path):
    from terrainstudio.learn.checkpoint import load_checkpoint
    from terrainstudio.learn.terrain.dataset import load_session_images
    from terrainstudio.learn.terrain.evaluate import evaluate_terrain, predict_images
    from terrainstudio.learn.terrain.train import TerrainOptions, train_terrain
    from terrainstudio.learn.trainer import TrainConfig

    torch.set_num_threads(1)
    opts = TerrainOptions(image_size=(96, 72), train_size=(64, 96), widths=[8, 16, 24], dilations=[2, 4],
                          val_sessions=[str(tiny_runs[1])])
    cfg = TrainConfig(out_dir=tmp_path / "m", epochs=100, max_steps=40, batch_size=8, lr=3e-3, threads=1,
                      progress=False, keep_last=False, select_metric="val_mean_acc", select_mode="max")
    res = train_terrain([str(p) for p in tiny_runs], opts, cfg)
    assert res.card.task == "terrain" and res.card.extra["class_names"][1] == "path"
    first, best = res.history[0], max(h["val_mean_acc"] for h in res.history if "val_mean_acc" in h)
    print("val mean acc", first.get("val_mean_acc"), "->", best)
    # the checkpoint round trip gives identical predictions
    model, card = load_checkpoint(tmp_path / "m", task="terrain")
    d = load_session_images(tiny_runs[1], size=(96, 72), class_ids=card.extra["class_ids"])
    p1 = predict_images(model, d["rgb"][:4])
    model2, _ = load_checkpoint(tmp_path / "m", task="terrain")
    p2 = predict_images(model2, d["rgb"][:4])
    np.testing.assert_array_equal(p1["cls"], p2["cls"])
    ev = evaluate_terrain([tmp_path / "m"], [tiny_runs[1]])[0]
    print(json.dumps({k: ev[k] for k in ("mean_class_accuracy", "per_class_accuracy", "score")}))
    conf = np.asarray(ev["confusion"])
    assert conf.sum() == ev["pixels"] > 0
    assert ev["score"]["pixels"] > 0 and np.isfinite(ev["score"]["rmse"])
    # a short run already beats chance (5 classes) against the true class images
    assert ev["mean_class_accuracy"] > 0.35


def test_worn_variant_changes_only_the_look(tmp_path):
    """terrain_classes_worn: the same geometry, truth and depth as terrain_classes, another look."""
    from terrainstudio.sessions import SessionReader
    from terrainstudio.sessions.simulate.run import SimConfig, simulate

    runs = {}
    for world in ("terrain_classes", "terrain_classes_worn"):
        cfg = SimConfig(world=world, seed=9, duration_s=3.0, features=False, keyframe_interval_s=3.0,
                        camera_rate_hz=1.0, image_width=80, image_height=60, name=world)
        runs[world] = SessionReader(simulate(cfg, tmp_path).path)
    a, b = runs["terrain_classes"], runs["terrain_classes_worn"]
    assert b.manifest["simulator"]["world"] == "terrain_classes_worn"
    for m in range(len(a.camera_frames("front"))):
        np.testing.assert_array_equal(a.truth_image_class("front", m), b.truth_image_class("front", m))
        np.testing.assert_array_equal(a.depth("front", m), b.depth("front", m))
        ia, ib = a.image("front", m).astype(float), b.image("front", m).astype(float)
        assert np.abs(ia - ib).mean() > 10  # another light and worn surfaces
