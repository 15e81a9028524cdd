"""Odometry + IMU pose fusion (fusion.py) on a generated bag whose wheel odometry over-turns 3x
against a consistent IMU, compared with the truth and with an independent integration."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import cumulative_trapezoid

from terrainstudio.core.rotations import rpy_to_matrix
from terrainstudio.sessions import SessionReader
from terrainstudio.sessions.importers import ImporterError
from terrainstudio.sessions.importers.bag import BagImportConfig, import_bag
from terrainstudio.sessions.importers.fusion import heading_rate_check, imu_heading
from terrainstudio.sessions.importers.imu_mount import estimate_imu_mount
from terrainstudio.testing.synthetic_bag import IMU_MOUNT_RPY, write_synthetic_bag


@pytest.fixture(scope="module")
def slipping(tmp_path_factory):
    d = tmp_path_factory.mktemp("slip")
    truth = write_synthetic_bag(d / "slip.bag", "ros1", duration_s=16.0, cloud_hz=1.0, cloud_points=100, image_hz=0.5, slope=0.0, odom_yaw_scale=3.0)
    return d, truth


def test_fused_path_follows_the_imu_not_the_slipping_odometry(slipping):
    d, truth = slipping
    r = SessionReader(import_bag(d / "slip.bag", d / "s", BagImportConfig(name="fused")))
    src = r.manifest["source"]
    assert src["pose_source"]["used"] == "fused" and src["pose_source"]["choice"].startswith("auto: fused")
    check = src["pose_source"]["fusion"]["heading_check"]
    # truth turns 0.1 rad/s * 16 s = 91.7 deg (0.05 s less: the last sample), the odometry 3x that
    assert check["imu_turn_deg"] == pytest.approx(np.degrees(0.1 * 15.95), abs=0.5)
    assert check["odom_turn_deg"] == pytest.approx(3 * np.degrees(0.1 * 15.95), abs=1.0)
    assert check["disagree"]
    warn = [w for w in src["warnings"] if "headings disagree" in w]
    assert len(warn) == 1 and "turned 274 deg" in warn[0] and "the IMU 91 deg" in warn[0], warn
    # odometry alone is metres off; the fused path within 1 cm and 1 mrad of the truth (15.9 m driven)
    odom_err = np.linalg.norm(r.odometry[:, :2] - truth.poses[:, :2], axis=1).max()
    err = np.linalg.norm(r.poses[:, :2] - truth.poses[:, :2], axis=1).max()
    assert odom_err > 3.0 and err < 0.01, (odom_err, err)
    assert np.abs(np.angle(np.exp(1j * (r.poses[:, 5] - truth.poses[:, 5])))).max() < 1e-3
    np.testing.assert_allclose(r.odometry[:, :5], truth.odom_poses[:, :5], atol=1e-9)  # the raw channel kept
    np.testing.assert_allclose(np.angle(np.exp(1j * (r.odometry[:, 5] - truth.odom_poses[:, 5]))), 0.0, atol=1e-9)


def test_fused_path_equals_an_independent_integration(slipping):
    """Gyro-only heading (no orientation pull) against scipy's trapezoid integral of the same gyro,
    with the odometry's step lengths along the midpoint heading."""
    d, truth = slipping
    r = SessionReader(import_bag(d / "slip.bag", d / "s", BagImportConfig(name="gyro", fusion_tau_s=None)))
    assert "gyro integral" in r.manifest["source"]["pose_source"]["fusion"]["heading"]
    ti = (truth.imu_t - truth.imu_t[0]) * 1e-9
    psi_i = cumulative_trapezoid(truth.imu_base[:, 5], ti, initial=0.0)  # base_link gyro z (level)
    to = (truth.t_ns - truth.imu_t[0]) * 1e-9
    psi = np.interp(to, ti, psi_i)
    step = np.diff(truth.odom_poses[:, :2], axis=0)
    yaw_o = truth.odom_poses[:, 5]
    # the odometry's step in its body frame at the step's start... turned by the mean correction
    dcor = 0.5 * ((psi - yaw_o)[1:] + (psi - yaw_o)[:-1])
    c, s = np.cos(dcor), np.sin(dcor)
    ref = np.vstack([[0.0, 0.0], np.cumsum(np.column_stack([c * step[:, 0] - s * step[:, 1], s * step[:, 0] + c * step[:, 1]]), 0)])
    np.testing.assert_allclose(r.poses[:, :2], ref, atol=1e-6)
    np.testing.assert_allclose(r.poses[:, 5], np.angle(np.exp(1j * psi)), atol=1e-6)
    # and the truth, within the Euler steps of the generated path (1 cm over 16 m)
    assert np.linalg.norm(r.poses[:, :2] - truth.poses[:, :2], axis=1).max() < 0.01


def test_agreeing_odometry_is_kept(tmp_path):
    truth = write_synthetic_bag(tmp_path / "ok.bag", "ros1", duration_s=3.0, cloud_points=100, slope=0.0)
    r = SessionReader(import_bag(tmp_path / "ok.bag", tmp_path / "s"))
    src = r.manifest["source"]
    assert src["pose_source"]["used"] == "fused" and not src["pose_source"]["fusion"]["heading_check"]["disagree"]
    assert not [w for w in src["warnings"] if "disagree" in w]
    np.testing.assert_allclose(r.poses, truth.poses, atol=1e-5)  # the IMU heading agrees to 5e-6 rad


@pytest.mark.parametrize("orientation", [True, False])
def test_noisy_biased_gyro(tmp_path, orientation):
    """A gyro with 0.003 rad/s bias and 0.01 rad/s noise: with the IMU orientation the filter pulls
    the bias out (steady lag = bias x tau = 6 mrad); the gyro alone drifts 0.003 x 16 s = 48 mrad;
    both stay far closer to the truth than the slipping odometry (15 m off)."""
    truth = write_synthetic_bag(tmp_path / "n.bag", "ros1", duration_s=16.0, cloud_hz=1.0, cloud_points=50, image_hz=0.5, slope=0.0,
                                odom_yaw_scale=3.0, gyro_bias=0.003, gyro_noise=0.01, imu_orientation=orientation)
    r = SessionReader(import_bag(tmp_path / "n.bag", tmp_path / "s"))
    fusion = r.manifest["source"]["pose_source"]["fusion"]
    assert ("pulled to the IMU orientation" in fusion["heading"]) == orientation
    err = np.linalg.norm(r.poses[:, :2] - truth.poses[:, :2], axis=1).max()
    yaw_err = np.abs(np.angle(np.exp(1j * (r.poses[:, 5] - truth.poses[:, 5])))).max()
    if orientation:
        assert err < 0.1 and yaw_err < 0.012, (err, yaw_err)
    else:
        assert err < 0.5 and yaw_err < 0.06, (err, yaw_err)


def test_odom_only_and_bad_mounting(slipping, tmp_path):
    d, truth = slipping
    r = SessionReader(import_bag(d / "slip.bag", d / "s", BagImportConfig(name="odom", pose_source="odom")))
    np.testing.assert_allclose(r.poses[:, :2], truth.odom_poses[:, :2], atol=1e-9)
    # an IMU whose mounting is unknown (not in tf): gravity lies along its y axis -> no fusion
    write_synthetic_bag(tmp_path / "m.bag", "ros1", duration_s=3.0, cloud_points=100, slope=0.0, imu_in_tf=False)
    r = SessionReader(import_bag(tmp_path / "m.bag", tmp_path / "s"))
    assert r.manifest["source"]["pose_source"]["used"] == "odom"
    assert any("gravity is 90 deg off" in w for w in r.manifest["source"]["warnings"])
    with pytest.raises(ImporterError, match="--pose-source fused: IMU: gravity is 90 deg off"):
        import_bag(tmp_path / "m.bag", tmp_path / "s", BagImportConfig(name="f", pose_source="fused"))


def test_heading_check_figures():
    t = (np.arange(0, 61, 0.05) * 1e9).astype(np.int64)
    s = (t - t[0]) * 1e-9
    imu = np.radians(275.0) * s / s[-1]
    odom = np.radians(2042.0) * s / s[-1]
    c = heading_rate_check(t, odom, imu)
    assert c.disagree and c.odom_turn_deg == pytest.approx(2042, abs=0.5) and c.imu_turn_deg == pytest.approx(275, abs=0.5)
    assert c.rate_rms_deg_s == pytest.approx((2042 - 275) / 61, rel=1e-3)
    noisy = imu + np.random.default_rng(0).normal(0, 0.002, len(t))
    assert not heading_rate_check(t, imu, noisy).disagree


def test_complementary_filter_pulls_a_biased_gyro_to_the_orientation():
    t = (np.arange(0, 30, 0.01) * 1e9).astype(np.int64)
    s = (t - t[0]) * 1e-9
    yaw = 0.2 * s
    gyro = np.column_stack([np.zeros_like(s), np.zeros_like(s), np.full_like(s, 0.2 + 0.01)])  # 0.01 rad/s bias
    psi = imu_heading(t, gyro, yaw, tau_s=2.0)
    assert np.abs(psi - yaw).max() < 0.01 * 2.0 * 1.05  # steady-state lag = bias * tau
    gyro_only = imu_heading(t, gyro, yaw, tau_s=None)
    assert gyro_only[-1] - yaw[-1] == pytest.approx(0.01 * s[-1], rel=1e-6)


def test_imu_mount_auto_keeps_a_body_frame_imu(tmp_path):
    """An IMU whose frame_id is base_link is not re-estimated by --imu-mount auto (on the 0.1
    slope without a still start the estimate would tilt it by the slope)."""
    truth = write_synthetic_bag(tmp_path / "b.bag", "ros1", duration_s=3.0, cloud_points=100, imu_mount_rpy=(0.0, 0.0, 0.0), imu_in_tf=False, imu_frame="base_link")
    r = SessionReader(import_bag(tmp_path / "b.bag", tmp_path / "s", BagImportConfig(imu_mount="auto")))
    notes = r.manifest["source"]["alignment"]
    assert notes["imu_mount"].startswith("identity: the IMU's frame_id is the body frame") and "imu_mount_estimate" not in notes
    near = np.abs(truth.imu_t[None, :] - r.timestamps[:, None]).argmin(1)
    np.testing.assert_allclose(r.imu, truth.imu_base[near], atol=1e-9)


def test_imu_mount_estimate_does_not_rest_on_slipping_odometry(tmp_path):
    """Odometry turning 3x the gyro would put the centripetal term 3x too large; the estimate
    takes the gyro's rate about the up axis instead and recovers the mounting."""
    mount = (0.4, -0.3, 2.2)
    truth = write_synthetic_bag(tmp_path / "e.bag", "ros1", duration_s=12.0, cloud_hz=1.0, cloud_points=50, image_hz=0.5, static_s=1.5, slope=0.0, imu_mount_rpy=mount, imu_in_tf=False, odom_yaw_scale=3.0)
    from terrainstudio.sessions.importers.bag import inspect_bag

    est = inspect_bag(tmp_path / "e.bag")["imu_mount_estimate"]
    R = rpy_to_matrix(*mount)
    ang = float(np.degrees(np.arccos(np.clip((np.trace(rpy_to_matrix(*est["rpy"]).T @ R) - 1) / 2, -1, 1))))
    assert "disagrees with the gyro" in est["note"] and ang < 1.5, (est, ang)
    # the same data with the odometry's rate trusted lands farther off
    R_bi = rpy_to_matrix(*mount)
    acc = truth.imu_base[:, :3] @ R_bi
    gyro = truth.imu_base[:, 3:] @ R_bi
    trusting = estimate_imu_mount(truth.imu_t, acc, gyro, truth.t_ns, truth.twist, max_rate_rms_deg_s=1e9)
    ang_t = float(np.degrees(np.arccos(np.clip((np.trace(trusting.R.T @ R) - 1) / 2, -1, 1))))
    assert ang_t > ang + 1.0, (ang_t, ang)
    assert IMU_MOUNT_RPY  # the default mounting constant stays exported
