"""``terrainstudio import ...`` through the Typer app: output, exit codes, clean errors, validation."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from terrainstudio.cli import app
from terrainstudio.testing.synthetic_bag import write_synthetic_bag

runner = CliRunner()


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    d = tmp_path_factory.mktemp("clibag")
    write_synthetic_bag(d / "r.bag", "ros1", duration_s=1.5, cloud_points=200)
    return d / "r.bag"


def test_import_help_lists_commands():
    res = runner.invoke(app, ["import", "--help"])
    assert res.exit_code == 0
    for cmd in ("bag", "clouds", "rgbd", "dem", "inspect"):
        assert cmd in res.output


def test_cli_inspect(bag):
    res = runner.invoke(app, ["import", "inspect", str(bag)])
    assert res.exit_code == 0, res.output
    assert "/lidar/points" in res.output and "--cloud-topic" in res.output and "sensor_msgs/msg/PointCloud2" in res.output
    res = runner.invoke(app, ["import", "inspect", str(bag), "--json"])
    info = json.loads(res.output)
    assert {t["topic"] for t in info["topics"]} >= {"/odom", "/imu/data", "/tf_static"}


def test_cli_bag_then_validate(bag, tmp_path):
    res = runner.invoke(app, ["import", "bag", str(bag), "--out", str(tmp_path), "--name", "cli", "--cloud-topic", "/lidar/points", "--odom-topic", "/odom", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "session written" in res.output
    res = runner.invoke(app, ["validate", str(tmp_path / "cli")])
    assert res.exit_code == 0, res.output
    # again without --overwrite: a clean error, exit code 2
    res = runner.invoke(app, ["import", "bag", str(bag), "--out", str(tmp_path), "--name", "cli", "--no-progress"])
    assert res.exit_code == 2 and "error:" in res.output and "Traceback" not in res.output


def test_cli_bad_input_is_one_line(bag, tmp_path):
    res = runner.invoke(app, ["import", "bag", str(bag), "--out", str(tmp_path), "--odom-topic", "/missing", "--no-progress"])
    assert res.exit_code == 2 and "/missing" in res.output and "Traceback" not in res.output
    res = runner.invoke(app, ["import", "bag", str(bag), "--out", str(tmp_path), "--imu-mount-rpy", "1,2", "--no-progress"])
    assert res.exit_code == 2 and "imu_mount_rpy" in res.output
    assert not any(tmp_path.iterdir())


def test_cli_progress_bar(bag, tmp_path):
    res = runner.invoke(app, ["import", "bag", str(bag), "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert "pass 1" in res.output and "keyframe heightmaps" in res.output


def test_cli_dem_and_clouds(tmp_path):
    import cv2
    import numpy as np

    img = np.full((10, 12), 50, np.uint8)
    cv2.imwrite(str(tmp_path / "m_100cm.png"), img)
    res = runner.invoke(app, ["import", "dem", str(tmp_path / "m_100cm.png"), "--out", str(tmp_path / "s"), "--resolution", "0.1"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["validate", str(tmp_path / "s" / "m_100cm")])
    assert res.exit_code == 0, res.output
    np.column_stack([np.random.default_rng(0).uniform(-3, 3, (100, 3)), np.zeros(100)]).astype(np.float32).tofile(tmp_path / "a.bin")
    (tmp_path / "c").mkdir()
    (tmp_path / "a.bin").rename(tmp_path / "c" / "a.bin")
    (tmp_path / "p.csv").write_text("a.bin,0,0,0,0,0,0\n")
    res = runner.invoke(app, ["import", "clouds", str(tmp_path / "c"), "--poses", str(tmp_path / "p.csv"), "--out", str(tmp_path / "s")])
    assert res.exit_code == 2 and "found 7" in res.output


def test_cli_depth_pair(tmp_path):
    from terrainstudio.sessions import SessionReader
    from terrainstudio.testing.synthetic_bag import write_synthetic_bag

    path = tmp_path / "d.bag"
    write_synthetic_bag(path, "ros1", duration_s=0.6, cloud_points=100, depth="16UC1", depth_camera="separate")
    res = runner.invoke(app, ["import", "inspect", str(path)])
    assert "--image-topic (depth 16UC1)" in res.output
    res = runner.invoke(app, ["import", "bag", str(path), "--out", str(tmp_path / "s"), "--name", "dp", "--depth-pair", "/depth_cam/image_raw=/front/image_raw", "--no-progress"])
    assert res.exit_code == 0, res.output
    r = SessionReader(tmp_path / "s" / "dp")
    assert sorted(r.cameras) == ["front", "rear"] and r.depth("front", 0) is not None
    res = runner.invoke(app, ["import", "bag", str(path), "--out", str(tmp_path / "s"), "--depth-pair", "/depth_cam/image_raw", "--no-progress"])
    assert res.exit_code == 2 and "--depth-pair: expected DEPTH_TOPIC=COLOUR_TOPIC" in res.output


def test_cli_imu_mount(bag, tmp_path):
    res = runner.invoke(app, ["import", "inspect", str(bag)])
    assert "IMU mounting estimate (/imu/data, frame imu_link): --imu-mount-rpy" in res.output
    res = runner.invoke(app, ["import", "bag", str(bag), "--out", str(tmp_path), "--name", "auto", "--imu-mount", "auto", "--no-progress"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["import", "bag", str(bag), "--out", str(tmp_path), "--imu-mount", "guess", "--no-progress"])
    assert res.exit_code == 2 and "imu_mount: expected one of ('tf', 'auto'), found 'guess'" in res.output
