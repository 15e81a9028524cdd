"""Bag import round trips (ROS1 .bag, ROS2 sqlite3 folder, ROS2 MCAP folder, bare .mcap) and bad input."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from terrainstudio.sessions import SessionReader, validate_session
from terrainstudio.sessions.importers import ImporterError
from terrainstudio.sessions.importers.bag import BagImportConfig, import_bag, inspect_bag
from terrainstudio.sessions.importers.geometry import transform_from_pose
from terrainstudio.testing.synthetic_bag import T_BASE_LIDAR, write_synthetic_bag


@pytest.fixture(scope="module", params=["ros1", "ros2", "mcap", "bare_mcap"])
def recording(request, tmp_path_factory):
    d = tmp_path_factory.mktemp(request.param)
    fmt = "mcap" if request.param == "bare_mcap" else request.param
    path = d / ("run.bag" if fmt == "ros1" else "run")
    truth = write_synthetic_bag(path, fmt, duration_s=3.0, cloud_points=800)
    if request.param == "bare_mcap":
        bare = d / "bare.mcap"
        shutil.copy(path / "run.mcap", bare)
        path = bare
    out = import_bag(path, d / "sessions", BagImportConfig(name="run"))
    return request.param, path, truth, out


def _no_leftovers(out_dir: Path) -> bool:
    return not out_dir.exists() or not any(out_dir.iterdir())


def test_roundtrip_validates(recording):
    _, _, _, out = recording
    problems = validate_session(out)
    assert [p for p in problems if p.severity == "error"] == []
    assert [p.message for p in problems] == []


def test_roundtrip_poses_and_channels(recording):
    _, _, truth, out = recording
    r = SessionReader(out)
    np.testing.assert_array_equal(r.timestamps, truth.t_ns)
    # odometry + IMU: the default pose source fuses them (heading from the IMU). The generated
    # gyro is the rate about body z, which on the 0.1 slope is 0.5 % off the yaw rate; the filter's
    # pull to the IMU orientation keeps the heading within 2 mrad over the run
    assert r.manifest["source"]["pose_source"]["used"] == "fused"
    np.testing.assert_allclose(r.poses, truth.poses, atol=2e-3)
    np.testing.assert_allclose(r.odometry, truth.poses, atol=1e-9)
    np.testing.assert_allclose(r.velocity, truth.twist, atol=1e-9)
    # IMU in base_link: rotated back through the /tf_static mounting, nearest sample in time
    near = np.abs(truth.imu_t[None, :] - r.timestamps[:, None]).argmin(1)
    np.testing.assert_allclose(r.imu, truth.imu_base[near], atol=1e-9)
    assert r.joint_names == sorted(truth.joint_names)
    np.testing.assert_allclose(r.joints, truth.joints, atol=1e-12)


def test_roundtrip_clouds(recording):
    _, _, truth, out = recording
    r = SessionReader(out)
    frames = np.searchsorted(truth.t_ns, truth.cloud_t)
    np.testing.assert_array_equal(r.lidar_frames, frames)
    T_bl = transform_from_pose(np.asarray(T_BASE_LIDAR))
    for s, (k, pts) in enumerate(zip(frames, truth.clouds_sensor)):
        got = r.lidar_scan(int(k))
        p = pts[:, :3].astype(np.float64)
        keep = np.linalg.norm(p, axis=1) >= 0.3
        want = p[keep] @ T_bl[:3, :3].T + T_bl[:3, 3]
        assert got.shape == (keep.sum(), 4)
        np.testing.assert_allclose(got[:, :3], want, atol=2e-5)
        np.testing.assert_allclose(got[:, 3], pts[keep, 3])


def test_roundtrip_images(recording):
    _, _, truth, out = recording
    r = SessionReader(out)
    assert sorted(r.cameras) == ["front", "rear"]
    front = r.camera("front")
    np.testing.assert_allclose(front.K, truth.K)
    assert (front.width, front.height) == (truth.images[0].shape[1], truth.images[0].shape[0])
    # optical frame from /tf_static: optical z = base_link x (looking forward)
    np.testing.assert_allclose(front.T_base_camera[:3, 2], [1.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_array_equal(r.camera_frames("front"), np.searchsorted(truth.t_ns, truth.image_t))
    for m, rgb in enumerate(truth.images):
        np.testing.assert_array_equal(r.image("front", m), rgb)
    for m, rgb in enumerate(truth.compressed):
        np.testing.assert_array_equal(r.image("rear", m), rgb)


def test_roundtrip_keyframe_heightmaps(recording):
    """Sparse from the scans up to t, ground truth from all scans, both matching the plane."""
    _, _, truth, out = recording
    r = SessionReader(out)
    assert len(r.keyframe_indices) >= 2 and r.keyframe_indices[0] == 0
    for kf, k in enumerate(r.keyframe_indices):
        sparse, gt = r.input_heightmap(kf), r.ground_truth_heightmap(kf)
        assert sparse.frame == gt.frame == "base_link" and gt.shape == (256, 256)
        # every sparse cell is also known in the ground truth, which is denser
        assert np.all(np.isfinite(gt.elevation)[np.isfinite(sparse.elevation)])
        assert gt.known_fraction() >= sparse.known_fraction()
        # heights: the plane z = slope * x_world, relative to base_link, in the yaw-aligned frame
        x, y, z, _, _, yaw = truth.poses[k]
        X, Y = gt.cell_centers()
        xw = x + np.cos(yaw) * X - np.sin(yaw) * Y
        plane = truth.slope * xw - z
        known = np.isfinite(gt.elevation)
        err = np.abs(gt.elevation[known] - plane[known])
        # world cells hold their highest point (up to half a cell uphill of the centre) and are
        # resampled bilinearly at the robot-centric cell centres; at the edge of the coverage only
        # a corner up to one cell away is known: within 1.5 cells' height change (docs/IMPORT.md)
        assert err.max() <= truth.slope * 0.1 * 1.5 + 1e-4
    assert r.input_heightmap(0).known_fraction() < r.ground_truth_heightmap(0).known_fraction()


def test_inspect_lists_topics(recording):
    kind, path, truth, _ = recording
    info = inspect_bag(path)
    by = {t["topic"]: t for t in info["topics"]}
    assert by["/odom"]["count"] == len(truth.t_ns) and by["/odom"]["type"] == "nav_msgs/msg/Odometry"
    assert by["/odom"]["rate_hz"] == pytest.approx(20.0, rel=1e-3)
    assert by["/lidar/points"]["role"] == "cloud" and by["/lidar/points"]["frame_id"] == "lidar"
    assert by["/imu/data"]["rate_hz"] == pytest.approx(50.0, rel=1e-3)
    assert info["format"] == {"ros1": "ros1", "ros2": "ros2", "mcap": "ros2", "bare_mcap": "mcap"}[kind]


def test_odometry_pose_source_is_exact(tmp_path):
    truth = write_synthetic_bag(tmp_path / "o.bag", "ros1", duration_s=2.0, cloud_points=100)
    r = SessionReader(import_bag(tmp_path / "o.bag", tmp_path / "s", BagImportConfig(pose_source="odom")))
    np.testing.assert_allclose(r.poses, truth.poses, atol=1e-9)
    assert r.manifest["source"]["pose_source"] == {"asked": "odom", "used": "odom", "choice": "odom (asked)", "fusion": None}


def test_poses_from_tf(tmp_path):
    truth = write_synthetic_bag(tmp_path / "tf.bag", "ros1", duration_s=2.0, pose_via_tf=True, cloud_points=300)
    out = import_bag(tmp_path / "tf.bag", tmp_path / "s", BagImportConfig(map_frame="odom", base_frame="base_link"))
    r = SessionReader(out)
    np.testing.assert_array_equal(r.timestamps, truth.t_ns)
    np.testing.assert_allclose(r.poses, truth.poses, atol=1e-9)
    assert r.odometry is None
    # a cloud moved with the interpolated pose equals the one from the exact pose
    T_bl = transform_from_pose(np.asarray(T_BASE_LIDAR))
    np.testing.assert_allclose(r.lidar_scan(0)[:, :3], (truth.clouds_sensor[0][:, :3].astype(float) @ T_bl[:3, :3].T + T_bl[:3, 3])[np.linalg.norm(truth.clouds_sensor[0][:, :3], axis=1) >= 0.3], atol=2e-5)


def test_frame_rate_and_config_yaml(tmp_path):
    write_synthetic_bag(tmp_path / "a.bag", "ros1", duration_s=2.0, cloud_points=200)
    cfgf = tmp_path / "topics.yaml"
    cfgf.write_text("name: thin\ntopics:\n  odom: /odom\n  imu: /imu/data\n  cloud: /lidar/points\n  image: [/front/image_raw]\nframe_rate_hz: 5\nmap:\n  resolution: 0.2\n  shape: [64, 64]\n  keyframe_spacing: 0.5\n")
    cfg = BagImportConfig.from_yaml(cfgf)
    out = import_bag(tmp_path / "a.bag", tmp_path / "s", cfg)
    r = SessionReader(out)
    assert r.n_frames == 10 and r.cameras == ["front"]
    assert np.all(np.diff(r.timestamps) >= 2e8 - 1)
    assert r.ground_truth_heightmap(0).shape == (64, 64) and r.ground_truth_heightmap(0).resolution == 0.2
    assert len(r.keyframe_indices) >= 3
    bad = tmp_path / "bad.yaml"
    bad.write_text("topics:\n  lidar: /x\n")
    with pytest.raises(ImporterError, match="topics.lidar"):
        BagImportConfig.from_yaml(bad)
    bad.write_text("clouds_topic: /x\n")
    with pytest.raises(ImporterError, match="clouds_topic"):
        BagImportConfig.from_yaml(bad)


# ---------------------------------------------------------------------- bad input
@pytest.fixture(scope="module")
def small_bag(tmp_path_factory):
    d = tmp_path_factory.mktemp("small")
    write_synthetic_bag(d / "s.bag", "ros1", duration_s=1.0, cloud_points=100)
    return d / "s.bag"


def test_truncated_bag(small_bag, tmp_path):
    data = small_bag.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ImporterError, match="cut.bag"):
        import_bag(cut, tmp_path / "out")
    assert _no_leftovers(tmp_path / "out")


def test_missing_topic(small_bag, tmp_path):
    with pytest.raises(ImporterError, match=r"--odom-topic /nope.*no such topic.*/odom"):
        import_bag(small_bag, tmp_path / "out", BagImportConfig(odom_topic="/nope"))
    assert _no_leftovers(tmp_path / "out")


def test_wrong_message_type(small_bag, tmp_path):
    with pytest.raises(ImporterError, match=r"--cloud-topic /imu/data: expected message type sensor_msgs/msg/PointCloud2, found sensor_msgs/msg/Imu"):
        import_bag(small_bag, tmp_path / "out", BagImportConfig(cloud_topics=["/imu/data"]))
    assert _no_leftovers(tmp_path / "out")


def test_cloud_without_xyz(tmp_path):
    write_synthetic_bag(tmp_path / "b.bag", "ros1", duration_s=1.0, cloud_points=50, bad_cloud_fields=True)
    with pytest.raises(ImporterError, match=r"/lidar/points: expected a PointCloud2 with fields x, y, z, found fields \['a', 'b', 'c', 'd'\]"):
        import_bag(tmp_path / "b.bag", tmp_path / "out")
    assert _no_leftovers(tmp_path / "out")


def test_not_a_bag_and_no_poses(tmp_path, small_bag):
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"this is not a bag")
    with pytest.raises(ImporterError, match="junk.bag"):
        import_bag(junk, tmp_path / "out")
    with pytest.raises(ImporterError, match="no such path"):
        import_bag(tmp_path / "missing.bag", tmp_path / "out")
    with pytest.raises(ImporterError, match="suffix"):
        import_bag(tmp_path / "x.txt", tmp_path / "out") if (tmp_path / "x.txt").write_text("x") else None
    with pytest.raises(ImporterError, match="pose_source"):
        import_bag(small_bag, tmp_path / "out", BagImportConfig(pose_source="slam"))
    assert _no_leftovers(tmp_path / "out")


def test_interrupt_leaves_no_session(small_bag, tmp_path):
    calls = []

    def progress(stage, done, total):
        calls.append(stage)
        if stage.startswith("pass 2"):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        import_bag(small_bag, tmp_path / "out", progress=progress)
    assert calls and _no_leftovers(tmp_path / "out")
