"""Validator: deliberately broken sessions, each answered by its own specific problem (no traceback)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from terrainstudio.sessions import SessionError, SessionReader, find_sessions, validate_session
from terrainstudio.testing.synthetic import make_synthetic_session


@pytest.fixture(scope="module")
def base_session(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sessions_validate")
    return make_synthetic_session(root, "base", n_frames=40, n_keyframes=4, grid_shape=(32, 32), n_images=3, image_size=(48, 36), lidar_points=32)


@pytest.fixture
def session(base_session, tmp_path) -> Path:
    dst = tmp_path / "broken"
    shutil.copytree(base_session, dst)
    return dst


def _manifest(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())


def _write_manifest(root: Path, m: dict) -> None:
    (root / "manifest.json").write_text(json.dumps(m))


def _resave(root: Path, rel: str, arr: np.ndarray, update_listing: bool = True) -> None:
    """Overwrite an array file; list its new dtype / shape in the manifest so only the format check fails."""
    np.save(root / rel, arr)
    if update_listing:
        m = _manifest(root)
        m["files"][rel].update(dtype=str(arr.dtype), shape=list(arr.shape))
        _write_manifest(root, m)


def _load(root: Path, rel: str) -> np.ndarray:
    return np.load(root / rel)


# Each case: (id, breaker, expected file, expected field, substring of the message or expected/found)
def _no_manifest(r):
    (r / "manifest.json").unlink()


def _bad_json(r):
    (r / "manifest.json").write_text('{"schema_version": 1,')


def _schema_2(r):
    m = _manifest(r)
    m["schema_version"] = 2
    _write_manifest(r, m)


def _no_robot(r):
    m = _manifest(r)
    del m["robot"]
    _write_manifest(r, m)


def _no_t_ns(r):
    (r / "frames/t_ns.npy").unlink()


def _t_float(r):
    _resave(r, "frames/t_ns.npy", _load(r, "frames/t_ns.npy").astype(np.float64))


def _t_not_monotonic(r):
    t = _load(r, "frames/t_ns.npy")
    t[10] = t[9]
    _resave(r, "frames/t_ns.npy", t)


def _pose_nan(r):
    p = _load(r, "frames/pose.npy")
    p[7, 2] = np.nan
    _resave(r, "frames/pose.npy", p)


def _pose_shape(r):
    _resave(r, "frames/pose.npy", _load(r, "frames/pose.npy")[:, :5].copy())


def _imu_short(r):
    _resave(r, "frames/imu.npy", _load(r, "frames/imu.npy")[:-1].copy())


def _kf_out_of_range(r):
    k = _load(r, "keyframes/frame_index.npy")
    k[-1] = 40
    _resave(r, "keyframes/frame_index.npy", k)


def _kf_truncated(r):
    p = r / "keyframes/sparse.npy"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])


def _kf_grid_shape(r):
    _resave(r, "keyframes/ground_truth.npy", _load(r, "keyframes/ground_truth.npy")[:, :16, :16].copy())


def _lidar_offsets(r):
    o = _load(r, "lidar/offsets.npy")
    o[-1] += 5
    _resave(r, "lidar/offsets.npy", o)


def _lidar_frame_order(r):
    f = _load(r, "lidar/frame_index.npy")
    f[3], f[4] = f[4], f[3]
    _resave(r, "lidar/frame_index.npy", f)


def _image_size(r):
    cv2.imwrite(str(r / "cameras/front/rgb/000001.png"), np.zeros((30, 40, 3), np.uint8))


def _missing_depth(r):
    (r / "cameras/front/depth/000002.png").unlink()


def _depth_8bit(r):
    cv2.imwrite(str(r / "cameras/front/depth/000000.png"), np.zeros((36, 48), np.uint8))


def _camera_frames_range(r):
    c = _load(r, "cameras/front/frame_index.npy")
    c[-1] = 99
    _resave(r, "cameras/front/frame_index.npy", c)


def _truth_unmarked(r):
    m = _manifest(r)
    m["files"]["truth/frame_class.npy"]["truth"] = False
    _write_manifest(r, m)


def _bad_K(r):
    m = _manifest(r)
    m["sensors"]["cameras"]["front"]["K"][0][0] = -10.0
    _write_manifest(r, m)


def _principal_point(r):
    m = _manifest(r)
    m["sensors"]["cameras"]["front"]["K"][0][2] = 500.0
    _write_manifest(r, m)


def _not_rigid(r):
    m = _manifest(r)
    m["sensors"]["cameras"]["front"]["T_base_camera"][0][0] = 2.0
    _write_manifest(r, m)


def _listing_mismatch(r):
    _resave(r, "frames/power.npy", _load(r, "frames/power.npy").astype(np.float32), update_listing=False)


def _flipper_mode(r):
    fm = _load(r, "frames/flipper_mode.npy")
    fm[3] = 9
    _resave(r, "frames/flipper_mode.npy", fm)


def _gt_inf(r):
    g = _load(r, "keyframes/ground_truth.npy")
    g[1, 5, 5] = np.inf
    _resave(r, "keyframes/ground_truth.npy", g)


def _escape(r):
    m = _manifest(r)
    m["files"]["../outside.npy"] = {"dtype": "float64", "shape": [1], "truth": False}
    _write_manifest(r, m)


def _tilt_degrees(r):
    _resave(r, "cameras/front/tilt.npy", np.rad2deg(_load(r, "cameras/front/tilt.npy")))


def _pickle(r):
    np.save(r / "frames/velocity.npy", np.array([{"a": 1}] * 40, dtype=object), allow_pickle=True)


def _class_range(r):
    c = _load(r, "truth/frame_class.npy")
    c[0] = 17
    _resave(r, "truth/frame_class.npy", c)


def _time_mismatch(r):
    m = _manifest(r)
    m["time"]["end_ns"] += 1
    _write_manifest(r, m)


def _count_images(r):
    m = _manifest(r)
    m["counts"]["images"]["front"] = 5
    _write_manifest(r, m)


CASES = [
    ("no_manifest", _no_manifest, "manifest.json", "file", "manifest.json is missing"),
    ("bad_json", _bad_json, "manifest.json", "json", "not valid JSON"),
    ("schema_version_2", _schema_2, "manifest.json", "schema_version", "unsupported schema_version 2"),
    ("no_robot", _no_robot, "manifest.json", "robot", "required key 'robot' is missing"),
    ("t_ns_missing", _no_t_ns, "frames/t_ns.npy", "file", "listed in the manifest but missing"),
    ("t_ns_float", _t_float, "frames/t_ns.npy", "dtype", "wrong dtype"),
    ("t_ns_not_monotonic", _t_not_monotonic, "frames/t_ns.npy", "values", "timestamps are not monotonic"),
    ("pose_nan", _pose_nan, "frames/pose.npy", "values", "non-finite poses"),
    ("pose_shape", _pose_shape, "frames/pose.npy", "shape", "(N=40, 6)"),
    ("imu_short", _imu_short, "frames/imu.npy", "shape", "(N=40, 6)"),
    ("keyframe_index_range", _kf_out_of_range, "keyframes/frame_index.npy", "values", "keyframe frame numbers out of range"),
    ("keyframe_truncated", _kf_truncated, "keyframes/sparse.npy", "size", "truncated"),
    ("keyframe_grid_shape", _kf_grid_shape, "keyframes/ground_truth.npy", "shape", "(K=4, H=32, W=32)"),
    ("lidar_offsets", _lidar_offsets, "lidar/offsets.npy", "values", "do not end at the number of points"),
    ("lidar_frame_order", _lidar_frame_order, "lidar/frame_index.npy", "values", "lidar scan frame numbers out of order"),
    ("image_size", _image_size, "cameras/front/rgb/000001.png", "size", "does not match the camera intrinsics"),
    ("depth_missing", _missing_depth, "cameras/front/depth/000002.png", "file", "depth images are missing"),
    ("depth_8bit", _depth_8bit, "cameras/front/depth/000000.png", "pixel format", "16-bit grey PNG"),
    ("camera_frames_range", _camera_frames_range, "cameras/front/frame_index.npy", "values", "camera front frame numbers out of range"),
    ("truth_unmarked", _truth_unmarked, "manifest.json", "files.truth/frame_class.npy.truth", "stored apart, below truth/, and marked truth"),
    ("K_negative_focal", _bad_K, "manifest.json", "sensors.cameras.front.K", "fx, fy > 0"),
    ("K_principal_point", _principal_point, "manifest.json", "sensors.cameras.front.K", "do not fit the image size"),
    ("extrinsics_not_rigid", _not_rigid, "manifest.json", "sensors.cameras.front.T_base_camera", "rigid transform"),
    ("listing_mismatch", _listing_mismatch, "frames/power.npy", "header", "as listed in manifest.json"),
    ("flipper_mode_range", _flipper_mode, "frames/flipper_mode.npy", "values", "channels.flipper_mode_names"),
    ("ground_truth_inf", _gt_inf, "keyframes/ground_truth.npy", "values", "never inf"),
    ("path_escape", _escape, "manifest.json", "files.../outside.npy", "escapes the session folder"),
    ("tilt_degrees", _tilt_degrees, "cameras/front/tilt.npy", "values", "degrees instead of radians"),
    ("pickled_array", _pickle, "frames/velocity.npy", "dtype", "pickles"),
    ("truth_class_range", _class_range, "truth/frame_class.npy", "values", "truth.class_names"),
    ("time_mismatch", _time_mismatch, "manifest.json", "time", "from frames/t_ns.npy"),
    ("image_count", _count_images, "manifest.json", "counts.images.front", "n_images"),
]


CONTENT_SCAN_CASES = {"ground_truth_inf"}


def test_base_session_is_valid(base_session):
    assert validate_session(base_session) == []


def _text(p) -> str:
    return f"{p.message} | expected {p.expected} | found {p.found}"


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_broken_session_gets_its_specific_problem(session, case):
    _, breaker, file, field, needle = case
    breaker(session)
    problems = validate_session(session)
    errors = [p for p in problems if p.severity == "error"]
    assert errors, f"no error found for {case[0]}"
    hits = [p for p in errors if p.file == file and p.field == field]
    assert hits, f"expected a problem at {file} :: {field}, got {[(p.file, p.field) for p in errors]}"
    assert any(needle in _text(p) for p in hits), [_text(p) for p in hits]
    for p in hits:  # every problem names expected and found
        assert p.expected and p.found
    # the same check on load (the default skips only the value scan of the big arrays)
    for mode in ("full",) + (() if case[0] in CONTENT_SCAN_CASES else (True,)):
        with pytest.raises(SessionError) as ei:
            SessionReader(session, validate=mode)
        assert any(p.file == file and p.field == field for p in ei.value.problems)
        assert file in str(ei.value)
    if case[0] in CONTENT_SCAN_CASES:
        SessionReader(session)  # opens: the big-array scan is left to `terrainstudio validate`


def test_messages_are_distinct_across_cases(base_session, tmp_path):
    """Ten+ broken sessions give ten+ different (file, field, message) answers."""
    seen = set()
    for i, (name, breaker, file, field, _) in enumerate(CASES):
        dst = tmp_path / f"c{i}"
        shutil.copytree(base_session, dst)
        breaker(dst)
        hit = next(p for p in validate_session(dst) if p.file == file and p.field == field)
        seen.add((hit.file, hit.field, hit.message))
    assert len(seen) >= 20


def test_cli_validate_broken_exit_1_no_traceback(session):
    from terrainstudio.cli import app

    _pose_nan(session)
    _image_size(session)
    r = CliRunner().invoke(app, ["validate", str(session)])
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output
    assert "FAIL" in r.output and "frames/pose.npy" in r.output and "cameras/front/rgb/000001.png" in r.output
    assert "expected:" in r.output and "found:" in r.output
    r = CliRunner().invoke(app, ["validate", str(session), "--json"])
    assert r.exit_code == 1
    rep = json.loads(r.output)
    assert rep["valid"] is False
    files = {p["file"] for p in rep["sessions"][0]["problems"]}
    assert {"frames/pose.npy", "cameras/front/rgb/000001.png"} <= files
    for p in rep["sessions"][0]["problems"]:
        assert set(p) == {"file", "field", "expected", "found", "message", "severity"}


def test_cli_validate_subprocess_garbage_no_traceback(tmp_path):
    """A real process on a folder of junk: exit 1, readable list, no traceback."""
    bad = tmp_path / "junk"
    (bad / "frames").mkdir(parents=True)
    (bad / "manifest.json").write_text("[1, 2")
    exe = Path(sys.executable).with_name("terrainstudio")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "terrainstudio.cli"]
    r = subprocess.run(cmd + ["validate", str(bad)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1
    assert "Traceback" not in r.stdout + r.stderr
    assert "manifest.json" in r.stdout and "not valid JSON" in r.stdout


def test_cli_validate_data_folder(base_session, tmp_path):
    from terrainstudio.cli import app

    data = tmp_path / "data"
    shutil.copytree(base_session, data / "good")
    shutil.copytree(base_session, data / "group" / "bad")
    _t_not_monotonic(data / "group" / "bad")
    (data / ".good.tmp-1-abc").mkdir()  # an unfinished write is not a session
    valid, invalid = find_sessions(data)
    assert valid == [data / "good"]
    assert [p for p, _ in invalid] == [data / "group" / "bad"]
    r = CliRunner().invoke(app, ["validate", str(data)])
    assert r.exit_code == 1
    assert "OK   " in r.output and "FAIL" in r.output and "2 session(s), 1 invalid" in r.output
    r = CliRunner().invoke(app, ["validate", str(data / "good")])
    assert r.exit_code == 0, r.output


def test_cli_info(base_session):
    from terrainstudio.cli import app

    r = CliRunner().invoke(app, ["info", str(base_session)])
    assert r.exit_code == 0, r.output
    assert "tracked_flippers" in r.output and "frames:     40" in r.output and "keyframes:  4 of 32 x 32" in r.output
    r = CliRunner().invoke(app, ["info", str(base_session), "--json"])
    s = json.loads(r.output)
    assert s["n_frames"] == 40 and s["cameras"]["front"]["images"] == 3 and s["truth"]["present"]


def test_validator_never_raises_on_odd_manifests(session):
    for m in ([], {"schema_version": 1}, {"schema_version": 1, "counts": "x", "files": 3}, {"schema_version": True}):
        (session / "manifest.json").write_text(json.dumps(m))
        probs = validate_session(session)
        assert probs and all(p.severity in ("error", "warning") for p in probs)
        assert not any(p.field == "validator" for p in probs), probs


def test_cli_info_data_folder_and_odd_paths(base_session, tmp_path):
    from terrainstudio.cli import app

    data = tmp_path / "data"
    shutil.copytree(base_session, data / "a")
    shutil.copytree(base_session, data / "b")
    _pose_nan(data / "b")
    r = CliRunner().invoke(app, ["info", str(data)])
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert "base" in r.output and "invalid session" in r.output and "terrainstudio validate" in r.output
    empty = tmp_path / "empty"
    empty.mkdir()
    r = CliRunner().invoke(app, ["validate", str(empty)])
    assert r.exit_code == 1 and "no session found" in r.output
    f = tmp_path / "file.txt"
    f.write_text("x")
    r = CliRunner().invoke(app, ["validate", str(f), "--json"])
    assert r.exit_code == 1
    rep = json.loads(r.output)
    assert rep["sessions"][0]["problems"][0]["found"] == "a file"
