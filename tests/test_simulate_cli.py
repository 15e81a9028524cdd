"""``terrainstudio simulate`` command: a short run is written and validates; bad options are refused."""

from __future__ import annotations

from typer.testing import CliRunner

from terrainstudio.cli import app
from terrainstudio.sessions import SessionReader, validate_session


def test_simulate_writes_a_valid_session(tmp_path):
    res = CliRunner().invoke(app, [
        "simulate", "--world", "terrain_patches", "--seed", "2", "--duration", "2", "--out", str(tmp_path),
        "--name", "patches", "--lidar-beams", "91", "--lidar-line-rate", "10", "--image-size", "160x120",
        "--no-features", "--truth-resolution", "0.1",
    ])
    assert res.exit_code == 0, res.output
    path = tmp_path / "patches"
    assert not [p for p in validate_session(path) if p.severity == "error"]
    r = SessionReader(path)
    assert r.n_frames == 40  # 2 s at the world's 20 Hz
    assert r.robot_name == "quadruped" and r.foot_contact is not None
    assert r.manifest["simulator"]["world"] == "terrain_patches"
    assert r.world_truth() is not None and r.frame_truth_class() is not None
    assert r.camera(r.cameras[0]).width == 160


def test_simulate_refuses_bad_options(tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["simulate", "--world", "moon", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "--world" in res.output and "moon" in res.output
    res = runner.invoke(app, ["simulate", "--world", "climbing_wall", "--out", str(tmp_path), "--image-size", "big"])
    assert res.exit_code == 2 and "WIDTHxHEIGHT" in res.output
    res = runner.invoke(app, ["simulate", "--world", "climbing_wall", "--out", str(tmp_path), "--duration", "-1"])
    assert res.exit_code == 2 and "duration" in res.output
    assert not res.exception or isinstance(res.exception, SystemExit)
