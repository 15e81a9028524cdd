"""Doc 000 support terrain: dataset, networks, losses and `train support` (terrainstudio.learn.support).

Independent references: the samples are compared with the SessionReader's arrays and a pose
transform written out here; the mirror augmentation is checked physically (the KKT-loss of a
mirrored sample equals the original's); the asymmetric loss against hand-computed values.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from terrainstudio.learn.support.dataset import (
    SupportDataset, attitude_rates, collate_support, joint_mirror_permutation, mirror_sample, quasi_static_frames,
)
from terrainstudio.learn.support.losses import LossWeights, kkt_consistency_loss, method_loss, reconstruction_loss
from terrainstudio.learn.support.networks import RigidTerrainNet, SoftTerrainNet, push_pull_fill
from terrainstudio.sessions import SessionReader


@pytest.fixture(scope="module")
def indoor(repo_root):
    return repo_root / "sample_data" / "indoor_obstacles"


@pytest.fixture(scope="module")
def flexible(repo_root):
    return repo_root / "sample_data" / "outdoor_flexible"


def test_sample_matches_the_session_arrays(indoor):
    r = SessionReader(indoor)
    ds = SupportDataset([indoor], crop=None, max_poses=400)
    kf = 2
    s = ds[kf]
    sparse = r.input_heightmap(kf).elevation
    assert s["input"].shape == (2, 256, 256) and ds.input_channels == ["height", "known"]
    np.testing.assert_array_equal(s["input"][1], np.isfinite(sparse).astype(np.float32))
    np.testing.assert_array_equal(s["input"][0], np.nan_to_num(sparse, nan=0.0))
    np.testing.assert_array_equal(s["target"], r.ground_truth_heightmap(kf).elevation)
    np.testing.assert_array_equal(s["support"], r.truth_support_heightmap(kf).elevation)
    # poses: true poses of the frames on the map, in the frame of the recorded keyframe pose
    ref = np.asarray(r.poses[r.keyframe_indices[kf]], float)
    tp = np.asarray(r.truth_poses, float)
    dx, dy = tp[:, 0] - ref[0], tp[:, 1] - ref[1]
    x = math.cos(ref[5]) * dx + math.sin(ref[5]) * dy
    y = -math.sin(ref[5]) * dx + math.cos(ref[5]) * dy
    half = 12.8 - 0.8 - 0.05  # margin 0.8 m inside the 25.6 m map (cell centres at +-12.75)
    on = (np.abs(x) <= half) & (np.abs(y) <= half)
    n = int(s["pose_mask"].sum())
    assert n == on.sum() and n > 0
    P = s["poses"][s["pose_mask"]]
    np.testing.assert_allclose(P[:, 0], x[on], atol=1e-4)
    np.testing.assert_allclose(P[:, 1], y[on], atol=1e-4)
    np.testing.assert_allclose(P[:, 2], tp[on, 2] - ref[2], atol=1e-4)
    np.testing.assert_allclose(P[:, 3:5], tp[on, 3:5], atol=1e-6)
    np.testing.assert_allclose(s["joints"][s["pose_mask"]], np.asarray(r.joints)[on], atol=1e-6)
    np.testing.assert_array_equal(s["center"], [0.0, 0.0])


def test_attitude_rates_of_an_analytic_motion():
    # roll = 0.3 sin(2 t), pitch = 0.1 t^2 (rad), sampled unevenly: rates 0.6 cos(2 t) and 0.2 t rad/s
    t = np.cumsum(np.r_[0.0, np.random.default_rng(0).uniform(0.004, 0.006, 2000)])
    poses = np.zeros((len(t), 6))
    poses[:, 3], poses[:, 4] = 0.3 * np.sin(2 * t), 0.1 * t ** 2
    rate = attitude_rates(poses, (t * 1e9).astype(np.int64))
    inner = slice(1, -1)  # central differences: second order inside, one-sided at the ends
    np.testing.assert_allclose(rate[inner, 0], np.degrees(0.6 * np.cos(2 * t[inner])), atol=2e-3)
    np.testing.assert_allclose(rate[inner, 1], np.degrees(0.2 * t[inner]), atol=2e-3)
    # a roll that wraps through +-pi is unwrapped, not a 360 deg jump
    poses[:, 3] = np.angle(np.exp(1j * (np.pi - 0.01 + 0.5 * t)))
    assert np.abs(attitude_rates(poses, (t * 1e9).astype(np.int64))[:, 0] - np.degrees(0.5)).max() < 1e-4  # ns rounding
    slow = np.zeros_like(poses)
    slow[:, 4] = 0.1 * t ** 2  # pitch rate 0.2 t rad/s: 5 deg/s at t = 0.436 s
    ok = quasi_static_frames(slow, (t * 1e9).astype(np.int64), 5.0)
    exact = np.degrees(0.2 * t) <= 5.0
    near = np.abs(np.degrees(0.2 * t) - 5.0) < 0.01  # the finite differences may decide these either way
    np.testing.assert_array_equal(ok[~near], exact[~near])
    assert ok.sum() > 50 and (~ok).sum() > 50
    assert quasi_static_frames(poses, t, None).all()
    with pytest.raises(ValueError, match="max_pose_rate"):
        quasi_static_frames(poses, t, 0.0)
    with pytest.raises(ValueError, match="increasing"):
        attitude_rates(poses[:3], np.array([0, 2, 1]))


def test_max_pose_rate_leaves_out_the_fast_frames(indoor):
    r = SessionReader(indoor)
    tp = np.asarray(r.truth_poses, float)
    t = np.asarray(r.timestamps, np.float64) * 1e-9
    # the rates by hand: a loop over the frames, central differences
    rate = np.zeros(len(tp))
    for i in range(len(tp)):
        a, b = max(i - 1, 0), min(i + 1, len(tp) - 1)
        rate[i] = np.degrees(np.abs((tp[b, 3:5] - tp[a, 3:5]) / (t[b] - t[a]))).max()
    thr = float(np.percentile(rate, 80))  # a fifth of the frames are "fast"
    kf = 2
    full = SupportDataset([indoor], crop=None, max_poses=400)[kf]
    slow = SupportDataset([indoor], crop=None, max_poses=400, max_pose_rate=thr)[kf]
    P_all, P_slow = full["poses"][full["pose_mask"]], slow["poses"][slow["pose_mask"]]
    ref = np.asarray(r.poses[r.keyframe_indices[kf]], float)
    half = 12.8 - 0.8 - 0.05
    dx, dy = tp[:, 0] - ref[0], tp[:, 1] - ref[1]
    on = (np.abs(math.cos(ref[5]) * dx + math.sin(ref[5]) * dy) <= half) & (np.abs(-math.sin(ref[5]) * dx + math.cos(ref[5]) * dy) <= half)
    keep = on & (rate <= thr)
    assert len(P_all) == on.sum() and len(P_slow) == keep.sum() and 0 < keep.sum() < on.sum()
    np.testing.assert_allclose(P_slow[:, 3:5], tp[keep, 3:5], atol=1e-6)
    # the input and the targets do not change
    np.testing.assert_array_equal(full["input"], slow["input"])
    np.testing.assert_array_equal(full["target"], slow["target"])


def test_crop_geometry_and_features(flexible):
    r = SessionReader(flexible)
    ds = SupportDataset([flexible], crop=64, features=True)
    assert ds.input_channels == ["height", "known", *r.feature_names]
    s = ds[1]
    assert s["input"].shape == (2 + len(r.feature_names), 64, 64) and np.isfinite(s["input"]).all()
    # an unaugmented crop is centred on the keyframe: cells 96..159 of the full map
    np.testing.assert_array_equal(s["target"], r.ground_truth_heightmap(1).elevation[96:160, 96:160])
    np.testing.assert_allclose(s["center"], [0.0, 0.0], atol=1e-6)
    # augmented crops: the crop's centre names where its cells are in the keyframe frame
    aug = SupportDataset([flexible], crop=64, augment=True, seed=3)
    full = r.ground_truth_heightmap(1)
    seen = set()
    for e in range(6):
        aug.set_epoch(e)
        a = aug[1]
        cx, cy = (float(v) for v in a["center"])
        i0 = int(round(cx / 0.1 + 127.5 - 31.5))  # centre -> first cell (axis 0 = x, axis 1 = y)

        def window(y):
            j0 = int(round(y / 0.1 + 127.5 - 31.5))
            return full.elevation[i0 : i0 + 64, j0 : j0 + 64]

        if np.array_equal(a["target"], window(cy), equal_nan=True):
            seen.add("plain")
        else:  # mirrored: the crop at -cy, flipped along y
            assert np.array_equal(a["target"][:, ::-1], window(-cy), equal_nan=True)
            seen.add("mirrored")
    assert seen == {"plain", "mirrored"}


def test_mirror_keeps_the_kkt_loss(indoor):
    """A mirrored sample is the same physical situation: equal KKT-loss for every pose."""
    r = SessionReader(indoor)
    robot = r.robot()
    perm = joint_mirror_permutation(r.joint_names)
    assert perm.tolist() == [1, 0, 3, 2]
    ds = SupportDataset([indoor], crop=64, max_poses=16)
    s = ds[3]
    s["center"] = np.array([0.3, -0.7], np.float32)  # an off-centre crop, to check the centre's sign
    m = mirror_sample(s, perm)
    hm = torch.from_numpy(np.nan_to_num(s["support"], nan=0.0))
    hm_m = torch.from_numpy(np.nan_to_num(m["support"], nan=0.0))
    # a rough map makes the check sensitive to any axis or sign slip
    g = torch.Generator().manual_seed(0)
    bump = torch.rand(64, 64, generator=g) * 0.05
    b0 = collate_support([s])
    b1 = collate_support([m])
    _, r0 = kkt_consistency_loss((hm + bump)[None], b0, robot)
    _, r1 = kkt_consistency_loss((hm_m + bump.flip(1))[None], b1, robot)
    assert r0["kkt_poses"] == r1["kkt_poses"] > 0
    assert r0["kkt"] == pytest.approx(r1["kkt"], rel=1e-5, abs=1e-12)
    # and not by accident: the unmirrored poses on the mirrored map give another loss
    _, r2 = kkt_consistency_loss((hm_m + bump.flip(1))[None], b0, robot)
    assert abs(r2["kkt"] - r0["kkt"]) > 1e-3 * r0["kkt"]


def test_soft_network_only_lowers_the_rigid_output():
    torch.manual_seed(0)
    net = SoftTerrainNet(in_channels=6, width=4, soft_width=4)
    x = torch.randn(2, 6, 32, 32)
    x[:, 1] = (x[:, 1] > 0).float()
    support, h_r = net(x, parts=True)
    assert support.shape == h_r.shape == (2, 32, 32)
    assert bool((support <= h_r).all()) and bool((support < h_r).any())
    torch.testing.assert_close(h_r, net.rigid(x))
    torch.testing.assert_close(net(x), support)
    wide = SoftTerrainNet(in_channels=6, width=4, soft_width=4, envelopes=[5, 9])
    s2, h2 = wide(x, parts=True)
    assert bool((s2 <= h2).all())
    with pytest.raises(ValueError, match="envelopes"):
        SoftTerrainNet(in_channels=6, envelopes=[4])


def test_rigid_network_starts_as_the_fill_and_keeps_measurements():
    net = RigidTerrainNet(2, width=4)
    h = torch.zeros(1, 16, 16)
    k = torch.zeros(1, 16, 16)
    h[0, 2, 3], k[0, 2, 3] = 0.4, 1
    h[0, 12, 12], k[0, 12, 12] = -0.2, 1
    with torch.no_grad():
        out = net(torch.stack([h, k], 1))
    torch.testing.assert_close(out, push_pull_fill(h, k))
    assert float(out[0, 2, 3]) == pytest.approx(0.4) and float(out[0, 12, 12]) == pytest.approx(-0.2)
    assert float(out.min()) >= -0.2 - 1e-6 and float(out.max()) <= 0.4 + 1e-6  # an average of the known
    with pytest.raises(ValueError, match=r"expected \(B, 2, H, W\)"):
        net(torch.zeros(1, 3, 16, 16))


def test_asymmetric_reconstruction_loss_by_hand():
    h = torch.tensor([[[0.0, 1.0, float("nan")], [2.0, 0.5, 0.0]]])
    pred = torch.tensor([[[0.5, 0.0, 9.0], [2.0, 0.7, -0.4]]])
    # errors pred - h on the 5 known cells: +0.5 (over), -1 (under), 0, +0.2 (over), -0.4 (under)
    for a in (1.0, 0.5, 0.0):
        want = (0.5**2 + (a * 1.0) ** 2 + 0 + 0.2**2 + (a * 0.4) ** 2) / 5
        assert float(reconstruction_loss(pred, h, a)) == pytest.approx(want, rel=1e-6)
    p = pred.clone().requires_grad_(True)
    reconstruction_loss(p, h, 1.0).backward()
    assert float(p.grad[0, 0, 2]) == 0.0  # an unknown cell gets no gradient
    with pytest.raises(ValueError):
        reconstruction_loss(pred, h, 1.5)


def test_method_losses_and_kkt_gradient(indoor):
    r = SessionReader(indoor)
    ds = SupportDataset([indoor], crop=32, max_poses=8)
    b = collate_support([ds[2], ds[3]])
    torch.manual_seed(0)
    net = RigidTerrainNet(2, width=4)
    w = LossWeights(kkt=2.0)
    loss_r, m_r = method_loss("r", False, net, b, r.robot(), w)
    loss_k, m_k = method_loss("r+kkt", False, net, b, r.robot(), w)
    assert m_r["rec"] == pytest.approx(m_k["rec"]) and m_k["kkt_poses"] == int(b["pose_mask"].sum())
    assert float(loss_k.detach()) == pytest.approx(m_k["rec"] + 2.0 * m_k["kkt"], rel=1e-5)
    loss_k.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())
    with pytest.raises(ValueError, match="method"):
        method_loss("r+x", False, net, b, r.robot(), w)


def test_train_support_cli_smoke(tmp_path, indoor, flexible):
    from terrainstudio.cli import app
    from terrainstudio.learn.checkpoint import load_checkpoint

    run = CliRunner().invoke
    out = tmp_path / "tiny_r"
    res = run(app, ["train", "support", "--method", "r", "--data", str(indoor), "--out", str(out), "--crop", "16",
                    "--val-crop", "16", "--batch", "2", "--width", "4", "--max-steps", "3", "--epochs", "1",
                    "--threads", "1", "--no-progress"])
    assert res.exit_code == 0, res.output
    model, card = load_checkpoint(out, task="support", robot="tracked_flippers")
    assert card.method == "r" and card.input_channels == ["height", "known"]
    assert card.extra["kind"] == "rigid" and {d["split"] for d in card.data} == {"train", "val"}
    assert all(len(d["hash"]) > 8 for d in card.data)
    assert model(torch.zeros(1, 2, 256, 256)).shape == (1, 256, 256)
    # soft r+kkt with features, its rigid part started from a rigid r checkpoint of the same channels
    base = tmp_path / "flex_r"
    common = ["--crop", "16", "--val-crop", "16", "--batch", "2", "--width", "4", "--soft-width", "4",
              "--max-steps", "2", "--epochs", "1", "--threads", "1", "--no-progress"]
    res = run(app, ["train", "support", "--method", "r", "--features", "--data", str(flexible), "--out", str(base), *common])
    assert res.exit_code == 0, res.output
    soft = tmp_path / "soft"
    res = run(app, ["train", "support", "--method", "r+kkt", "--soft", "--init", str(base), "--data", str(flexible),
                    "--out", str(soft), "--w-kkt", "10", "--kkt-c", "5", *common])
    assert res.exit_code == 0, res.output
    model, card = load_checkpoint(soft, task="support")
    assert card.extra["options"]["weights"]["kkt"] == 10.0 and card.extra["options"]["weights"]["C"] == 5.0
    assert card.extra["kind"] == "soft" and card.input_channels[2:] == SessionReader(flexible).feature_names
    assert json.loads((soft / "card.json").read_text())["method"] == "r+kkt soft"
    assert card.extra["options"]["max_pose_rate"] is None
    fast = tmp_path / "quasi_static"
    res = run(app, ["train", "support", "--method", "r+kkt", "--data", str(indoor), "--out", str(fast),
                    "--max-pose-rate", "10", *common])
    assert res.exit_code == 0, res.output
    assert load_checkpoint(fast, task="support")[1].extra["options"]["max_pose_rate"] == 10.0
    decayed = tmp_path / "cosine"
    res = run(app, ["train", "support", "--method", "r+kkt", "--data", str(indoor), "--out", str(decayed),
                    "--lr-decay", "cosine", *common])
    assert res.exit_code == 0, res.output
    assert load_checkpoint(decayed, task="support")[1].config["lr_decay"] == "cosine"
    i = common.index("--max-steps")
    no_length = common[:i] + common[i + 2:]
    res = run(app, ["train", "support", "--method", "r", "--data", str(indoor), "--out", str(tmp_path / "nolen"),
                    "--lr-decay", "cosine", *no_length])
    assert res.exit_code == 2 and "needs max_steps" in res.output and not (tmp_path / "nolen").exists()
    res = run(app, ["train", "support", "--method", "r+kkt", "--data", str(indoor), "--out", str(tmp_path / "neg"),
                    "--max-pose-rate", "-1", *common])
    assert res.exit_code == 2 and "max_pose_rate" in res.output
    # bad input: one error line, exit code 2
    res = run(app, ["train", "support", "--method", "r+kkt", "--init", str(base), "--data", str(indoor), "--out",
                    str(tmp_path / "bad"), *common])
    assert res.exit_code == 2 and "input channels" in res.output
    res = run(app, ["train", "support", "--method", "r", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "x")])
    assert res.exit_code == 2 and "no such folder" in res.output


def test_pose_regressor_patches_and_r_p_smoke(tmp_path, indoor):
    """Patches are the map under the robot in its yaw-aligned frame (exact on a plane); r+p trains."""
    from terrainstudio.cli import app
    from terrainstudio.learn.checkpoint import load_checkpoint
    from terrainstudio.learn.support.pose_regressor import load_regressor, sample_patches

    H, W, res, cx, cy = 40, 50, 0.1, 0.3, -0.2
    i, j = torch.meshgrid(torch.arange(H).double(), torch.arange(W).double(), indexing="ij")
    X, Y = cx + (i - (H - 1) / 2) * res, cy + (j - (W - 1) / 2) * res
    h = (0.2 * X - 0.3 * Y)[None]
    pose = torch.tensor([[0.5, 0.4, 0.0, 0.0, 0.0, 0.7]], dtype=torch.float64)
    p = sample_patches(h, torch.tensor([0]), pose, res, torch.tensor([[cx, cy]], dtype=torch.float64), size=4, spacing=0.1)
    a = (np.arange(4) - 1.5) * 0.1
    A, B = np.meshgrid(a, a, indexing="ij")
    px = 0.5 + math.cos(0.7) * A - math.sin(0.7) * B
    py = 0.4 + math.sin(0.7) * A + math.cos(0.7) * B
    np.testing.assert_allclose(p[0].numpy(), 0.2 * px - 0.3 * py, atol=1e-9)

    run = CliRunner().invoke
    common = ["--threads", "1", "--no-progress"]
    base = tmp_path / "r"
    res1 = run(app, ["train", "support", "--method", "r", "--data", str(indoor), "--out", str(base), "--crop", "32",
                     "--val-crop", "32", "--width", "4", "--max-steps", "1", "--epochs", "1", *common])
    assert res1.exit_code == 0, res1.output
    reg = tmp_path / "g"
    res2 = run(app, ["train", "pose-regressor", "--data", str(indoor), "--maps", str(base), "--out", str(reg),
                     "--epochs", "1", "--random-per-map", "4", "--passes", "1", *common])
    assert res2.exit_code == 0, res2.output
    g = load_regressor(reg, robot="tracked_flippers")
    assert not any(q.requires_grad for q in g.parameters())
    rp = tmp_path / "rp"
    res3 = run(app, ["train", "support", "--method", "r+p", "--regressor", str(reg), "--init", str(base), "--data", str(indoor),
                     "--out", str(rp), "--crop", "32", "--val-crop", "32", "--width", "4", "--max-steps", "2", "--epochs", "1", *common])
    assert res3.exit_code == 0, res3.output
    _, card = load_checkpoint(rp, task="support")
    assert card.method == "r+p" and card.extra["options"]["regressor"] == str(reg)
    res4 = run(app, ["train", "support", "--method", "r+p", "--data", str(indoor), "--out", str(tmp_path / "x"), *common])
    assert res4.exit_code == 2 and "regressor" in res4.output


def test_training_is_a_job_with_progress_and_cancel(tmp_path, indoor):
    """`train support` runs as a job of kind train of the workspace's job service: progress per batch,
    and a cancel stops after the current step keeping the checkpoint selected so far."""
    import threading
    import time

    from terrainstudio.learn.checkpoint import load_checkpoint
    from terrainstudio.learn.support.train import SupportOptions
    from terrainstudio.learn.trainer import TrainConfig
    from terrainstudio.workspace import Workspace

    opts = SupportOptions(method="r", crop=16, val_crop=16, width=4)
    ws = Workspace(tmp_path)
    try:
        done = ws.submit_training([indoor], opts, TrainConfig(out_dir=tmp_path / "done", epochs=1, batch_size=2,
                                                             max_steps=3, threads=1, progress=False))
        assert ws.jobs.wait(done.id, 300).status == "done", done.error
        assert done.kind == "train" and done.result["stopped"] == "max_steps" and done.done == done.total > 0
        assert done.stage.startswith("support epoch 1/1")
        load_checkpoint(done.result["out"], task="support")
        # cancel: the job stops at the next step, its checkpoint (selected so far) stays loadable
        seen = threading.Event()
        job = ws.submit_training([indoor], opts, TrainConfig(out_dir=tmp_path / "cancelled", epochs=1000, batch_size=2,
                                                            threads=1, progress=False))
        ws.jobs.add_listener(lambda j: seen.set() if j.id == job.id else None)
        t0 = time.time()
        while job.done < 2 and time.time() - t0 < 120:
            time.sleep(0.05)
        ws.jobs.cancel(job.id)
        assert ws.jobs.wait(job.id, 300).status == "cancelled" and seen.wait(10)
        assert job.result["stopped"] == "cancelled"
        load_checkpoint(job.result["out"], task="support")
    finally:
        ws.close()
