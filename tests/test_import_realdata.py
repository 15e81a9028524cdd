"""Imports of the real third-party recordings in ../shared/realdata (skipped when absent)."""

from __future__ import annotations

import numpy as np
import pytest

from terrainstudio.sessions import SessionReader, validate_session
from terrainstudio.sessions.importers.bag import BagImportConfig, import_bag, inspect_bag
from terrainstudio.sessions.importers.clouds import import_clouds
from terrainstudio.sessions.importers.maps import MapConfig
from terrainstudio.sessions.importers.raster import import_dem

# PROVENANCE.md: the Husky's IMU is mounted rotated +90 deg about x and -90 deg about z
HUSKY_IMU_MOUNT = [np.pi / 2, 0.0, -np.pi / 2]


@pytest.fixture(scope="module")
def husky(realdata, tmp_path_factory):
    bag = realdata / "ros1_bag_husky" / "test1.bag"
    if not bag.is_file():
        pytest.skip("husky bag absent")
    out = import_bag(bag, tmp_path_factory.mktemp("husky"), BagImportConfig(imu_mount_rpy=HUSKY_IMU_MOUNT))
    return bag, out


def test_husky_inspect(husky):
    bag, _ = husky
    info = inspect_bag(bag)
    by = {t["topic"]: t for t in info["topics"]}
    assert by["/imu/data"]["count"] == 11865 and by["/husky_velocity_controller/odom"]["count"] == 3952
    assert by["/fix"]["role"] == "gps"  # NavSatFix: the GPS signal and the georeference
    assert 390 < info["duration_s"] < 400


def test_husky_bag_imports_level(husky):
    _, out = husky
    assert [p for p in validate_session(out) if p.severity == "error"] == []
    r = SessionReader(out)
    assert r.n_frames == 3952 and 390 < r.duration_s < 400
    roll, pitch = np.degrees(r.poses[:, 3]), np.degrees(r.poses[:, 4])
    # flat parking lot: the mounting-corrected IMU attitude stays within a few degrees of level
    assert np.abs(roll).max() < 6 and np.abs(pitch).max() < 6
    assert np.percentile(np.abs(roll), 95) < 3 and np.percentile(np.abs(pitch), 95) < 3
    # the accelerometer, rotated into base_link, reads gravity up
    acc = np.nanmean(r.imu[:, :3], 0)
    assert acc[2] == pytest.approx(9.8, abs=0.2) and np.hypot(acc[0], acc[1]) < 0.5
    # odometry path length plausible for 395 s of driving (a Husky drives up to ~1 m/s)
    length = np.linalg.norm(np.diff(r.poses[:, :2], axis=0), axis=1).sum()
    assert 100 < length < 395 * 1.2
    speed = np.nanmedian(r.velocity[:, 0])
    assert 0.2 < speed < 1.5


def test_husky_imu_mount_estimate_near_documented(husky, tmp_path):
    """The Husky does not start still (it drives off at 0.18 m/s from the first message), so
    gravity and the yaw come from the whole-run fit against odometry; the estimate is within a few
    degrees of PROVENANCE.md's 1.5708, 0, -1.5708, and --imu-mount auto imports the run level."""
    from terrainstudio.core.rotations import rpy_to_matrix

    bag, _ = husky
    est = inspect_bag(bag)["imu_mount_estimate"]
    assert est is not None and est["imu_topic"] == "/imu/data" and est["yaw_observable"]
    assert est["static_s"] == 0.0  # no still start in this bag
    R_est, R_doc = rpy_to_matrix(*est["rpy"]), rpy_to_matrix(*HUSKY_IMU_MOUNT)
    up_err = np.degrees(np.arccos(np.clip((R_est.T @ [0, 0, 1]) @ (R_doc.T @ [0, 0, 1]), -1, 1)))
    total = np.degrees(np.arccos(np.clip((np.trace(R_est.T @ R_doc) - 1) / 2, -1, 1)))
    assert up_err < 2.0 and total < 8.0, (est["rpy"], up_err, total)
    r = SessionReader(import_bag(bag, tmp_path, BagImportConfig(name="auto", imu_mount="auto", frame_rate_hz=2.0)))
    assert r.manifest["source"]["alignment"]["imu_mount"].startswith("estimated")
    roll, pitch = np.degrees(r.poses[:, 3]), np.degrees(r.poses[:, 4])
    assert np.percentile(np.abs(roll), 95) < 3 and np.percentile(np.abs(pitch), 95) < 3


def test_husky_without_mounting_is_not_level(realdata, husky, tmp_path):
    """The check above is not vacuous: ignoring the mounting gives ~90 deg roll."""
    bag, _ = husky
    r = SessionReader(import_bag(bag, tmp_path, BagImportConfig(name="raw", frame_rate_hz=1.0)))
    assert np.abs(np.degrees(np.median(r.poses[:, 3]))) > 60


def test_las_ground_dem_matches_class2(realdata, tmp_path):
    import laspy

    f = realdata / "laspy" / "file_with_both_wkt_and_geotiff_vlrs.las"
    if not f.is_file():
        pytest.skip("LAS file absent")
    res = 1.0
    out = import_clouds(f, tmp_path, classes=[2], map_config=MapConfig(resolution=res, shape=(64, 64), ceiling=None, statistic="mean"))
    assert [p for p in validate_session(out) if p.severity == "error"] == []
    r = SessionReader(out)
    gt = r.ground_truth_heightmap(0)
    las = laspy.read(str(f))
    g = np.asarray(las.classification) == 2
    pts = np.column_stack([las.x[g], las.y[g], las.z[g]]) - r.poses[0, :3]
    v = gt.sample(pts[:, :2], mode="nearest")
    assert np.isfinite(v).all()
    assert np.abs(v - pts[:, 2]).max() <= res  # within the cell size
    assert len(r.lidar_scan(0)) == g.sum()


def test_autzen_laz_imports(realdata, tmp_path):
    f = realdata / "laspy" / "autzen_trim.laz"
    if not f.is_file():
        pytest.skip("LAZ file absent")
    out = import_clouds(f, tmp_path, classes=[2], map_config=MapConfig(resolution=5.0, shape=(256, 256), ceiling=None, statistic="mean"))
    r = SessionReader(out)
    gt = r.ground_truth_heightmap(0)
    assert gt.known_fraction() > 0.1 and len(r.lidar_scan(0)) == 26107


def test_stairs_png_steps_visible(realdata, tmp_path):
    f = realdata / "elevation_png" / "realStairs_125cm.png"
    if not f.is_file():
        pytest.skip("stairs PNG absent")
    out = import_dem(f, tmp_path, resolution=0.04)
    assert [p for p in validate_session(out) if p.severity == "error"] == []
    r = SessionReader(out)
    hm = r.ground_truth_heightmap(0)
    assert hm.shape == (122, 71) and 0.8 < hm.known_fraction() < 0.95
    # a profile across the stairs (image row 30 -> y index 71 - 1 - 30, along x = image columns)
    j = 71 - 1 - 30
    prof = np.array([np.nanmedian(hm.elevation[i - 2:i + 3, j - 2:j + 3]) for i in (15, 27, 40, 52)])
    steps = -np.diff(prof)  # descending along +x
    assert np.all(steps > 0.12) and np.all(steps < 0.25), steps
    assert np.ptp(steps) < 0.06  # regular steps (~0.19 m)
