"""IMU mounting estimated from gravity (still start) and the robot's accelerations (odometry)."""

from __future__ import annotations

import numpy as np
import pytest

from terrainstudio.core.rotations import rpy_to_matrix
from terrainstudio.sessions import SessionReader
from terrainstudio.sessions.importers.bag import BagImportConfig, import_bag, inspect_bag
from terrainstudio.sessions.importers.imu_mount import GRAVITY, estimate_imu_mount
from terrainstudio.testing.synthetic_bag import write_synthetic_bag

MOUNT = (0.4, -0.3, 2.2)


def _angle_deg(R1, R2) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R1.T @ R2) - 1) / 2, -1, 1))))


def _drive(R_bi, still_s=2.0, duration_s=40.0, noise=0.05, seed=0):
    """IMU (100 Hz, in its frame) and odometry (20 Hz) of a robot on level ground: still, then
    speeding up, turning and braking."""
    rng = np.random.default_rng(seed)
    ot = np.arange(0, duration_s, 0.05)
    vx = np.where(ot < still_s, 0.0, 0.8 + 0.6 * np.sin(0.4 * (ot - still_s)) * (ot > still_s + 1))
    vx = np.convolve(vx, np.ones(20) / 20, mode="same")
    wz = np.where(ot < still_s, 0.0, 0.3 * np.sin(0.25 * (ot - still_s)))
    it = np.arange(0, duration_s, 0.01)
    v, w = np.interp(it, ot, vx), np.interp(it, ot, wz)
    dv = np.gradient(v, it)
    f_b = np.column_stack([dv, v * w, np.full(len(it), GRAVITY)])
    acc = f_b @ R_bi + rng.normal(0, noise, (len(it), 3))  # R^T f per row
    gyro = np.column_stack([np.zeros(len(it)), np.zeros(len(it)), w]) @ R_bi + rng.normal(0, 0.002, (len(it), 3))
    ns = lambda s: (np.asarray(s) * 1e9).astype(np.int64)  # noqa: E731
    return ns(it), acc, gyro, ns(ot), np.column_stack([vx, np.zeros_like(vx), wz])


@pytest.mark.parametrize("mount", [MOUNT, (np.pi / 2, 0.0, -np.pi / 2), (0.0, 0.0, 0.0), (3.0, 0.2, -0.5)])
def test_estimate_recovers_the_rotation(mount):
    R = rpy_to_matrix(*mount)
    est = estimate_imu_mount(*_drive(R))
    assert est is not None and est.yaw_observable
    assert _angle_deg(est.R, R) < 1.0, (est.rpy, mount)
    assert est.static_s == pytest.approx(1.5, abs=0.1) and est.n_static > 140  # smoothing starts the motion 0.5 s early
    np.testing.assert_allclose(rpy_to_matrix(*est.rpy), est.R, atol=1e-9)


def test_gravity_only_leaves_the_yaw_unobservable():
    R = rpy_to_matrix(*MOUNT)
    it, acc, gyro, _, _ = _drive(R, still_s=50.0, duration_s=5.0)
    est = estimate_imu_mount(it, acc, gyro)  # no odometry
    assert est is not None and not est.yaw_observable and "not observable" in est.note
    up_true = R.T @ [0, 0, 1]
    up_est = est.R.T @ [0, 0, 1]
    assert np.degrees(np.arccos(np.clip(up_true @ up_est, -1, 1))) < 0.5  # the tilt is right
    assert est.rpy[2] == pytest.approx(0.0, abs=1e-9)
    # turning from the start and no odometry: nothing to estimate from (at constant velocity in a
    # straight line the IMU alone could not tell, and gravity would still be right)
    gyro = gyro + [0.0, 0.0, 0.2] @ R
    assert estimate_imu_mount(it, acc, gyro) is None


def test_bag_with_unknown_mounting(tmp_path):
    """No mounting in tf or config: inspect estimates it, --imu-mount auto uses it."""
    path = tmp_path / "m.bag"
    truth = write_synthetic_bag(path, "ros1", duration_s=8.0, cloud_hz=2.0, cloud_points=100, image_hz=1.0, static_s=1.5, slope=0.0, imu_mount_rpy=MOUNT, imu_in_tf=False)
    info = inspect_bag(path)
    est = info["imu_mount_estimate"]
    assert est["imu_topic"] == "/imu/data" and est["odom_topic"] == "/odom" and est["yaw_observable"]
    R = rpy_to_matrix(*MOUNT)
    assert _angle_deg(rpy_to_matrix(*est["rpy"]), R) < 1.5
    assert est["static_s"] >= 1.0

    out = import_bag(path, tmp_path / "s", BagImportConfig(name="auto", imu_mount="auto"))
    r = SessionReader(out)
    notes = r.manifest["source"]["alignment"]
    assert notes["imu_mount"].startswith("estimated (--imu-mount auto)") and notes["imu_mount_estimate"]["yaw_observable"]
    near = np.abs(truth.imu_t[None, :] - r.timestamps[:, None]).argmin(1)
    np.testing.assert_allclose(r.imu, truth.imu_base[near], atol=0.25)  # base_link IMU, within the estimate's error
    assert np.degrees(np.abs(r.poses[:, 3:5])).max() < 1.5  # level ground: roll and pitch from the IMU ~ 0

    plain = SessionReader(import_bag(path, tmp_path / "s", BagImportConfig(name="plain")))
    assert plain.manifest["source"]["alignment"]["imu_mount"].startswith("identity")
    assert np.degrees(np.abs(plain.poses[:, 3:5])).max() > 10  # the unrotated IMU tilts the robot


def test_config_and_tf_win_over_auto(tmp_path):
    path = tmp_path / "tf.bag"
    write_synthetic_bag(path, "ros1", duration_s=2.0, cloud_hz=2.0, cloud_points=100, image_hz=1.0, static_s=1.0, slope=0.0)
    r = SessionReader(import_bag(path, tmp_path / "s", BagImportConfig(name="tf", imu_mount="auto")))
    assert r.manifest["source"]["alignment"]["imu_mount"] == "tf base_link -> imu_link"
    with pytest.raises(ValueError, match="imu_mount: expected one of"):
        BagImportConfig(imu_mount="guess").check()
