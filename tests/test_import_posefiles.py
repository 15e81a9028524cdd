"""Standard pose files for `import clouds` (TUM, slambook xyzq, KITTI 3 x 4, 4 x 4 per line / per
block, Open3D trajectory.log, a folder of per-scan files; y-up worlds; optical sensor frames) and
single scans without poses (issue 20 points 3 and 5)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from terrainstudio.core.rotations import rpy_to_quat_xyzw
from terrainstudio.sessions import SessionReader, validate_session
from terrainstudio.sessions.importers import ImporterError
from terrainstudio.sessions.importers.clouds import import_clouds
from terrainstudio.sessions.importers.geometry import OPTICAL_FORWARD, invert, transform_from_pose
from terrainstudio.sessions.importers.maps import MapConfig
from terrainstudio.sessions.importers.posefiles import read_pose_file, up_axis_rotation

POSES = np.array([[0.0, 0.0, 0.3, 0.0, 0.0, 0.0], [1.0, 0.1, 0.35, 0.02, -0.05, 0.1], [2.0, 0.3, 0.4, 0.01, -0.05, 0.2], [3.0, 0.6, 0.45, 0.0, -0.05, 0.3]])
SLOPE = 0.05
MC = MapConfig(keyframe_spacing=1.5)


def _plane_scans(T_ws: np.ndarray, n: int = 400, seed: int = 0) -> list[np.ndarray]:
    """Points of the world plane z = SLOPE x around each sensor pose, in the sensor frame."""
    rng = np.random.default_rng(seed)
    out = []
    for T in T_ws:
        gx = T[0, 3] + rng.uniform(-5, 5, n)
        gy = T[1, 3] + rng.uniform(-5, 5, n)
        pw = np.column_stack([gx, gy, SLOPE * gx])
        Ti = invert(T)
        ps = pw @ Ti[:3, :3].T + Ti[:3, 3]
        out.append(ps[np.linalg.norm(ps, axis=1) >= 0.3])
    return out


def _write_bins(folder: Path, scans: list[np.ndarray], names=None) -> list[str]:
    folder.mkdir(parents=True, exist_ok=True)
    names = names or [f"{k:06d}.bin" for k in range(len(scans))]
    for nm, p in zip(names, scans):
        np.column_stack([p, np.full(len(p), 5.0)]).astype(np.float32).tofile(folder / nm)
    return names


def _fmt(v) -> str:
    return " ".join(repr(float(x)) for x in np.ravel(v))


def _write_poses(path: Path, fmt: str, T: np.ndarray) -> None:
    R = T[:, :3, :3]
    from terrainstudio.sessions.importers.geometry import _matrix_to_wxyz

    q = _matrix_to_wxyz(R)  # wxyz
    xyzw = np.column_stack([q[:, 1:], q[:, :1]])
    if fmt == "tum":
        txt = "# timestamp tx ty tz qx qy qz qw\n" + "".join(f"{0.1 * k + 100} {_fmt(T[k, :3, 3])} {_fmt(xyzw[k])}\n" for k in range(len(T)))
    elif fmt == "xyzq":
        txt = "".join(f"{_fmt(T[k, :3, 3])} {_fmt(xyzw[k])}\n" for k in range(len(T)))
    elif fmt == "kitti":
        txt = "".join(_fmt(T[k, :3, :]) + "\n" for k in range(len(T)))
    elif fmt == "matrix_line":
        txt = "".join(_fmt(T[k]) + "\n" for k in range(len(T)))
    elif fmt == "log":
        txt = "".join(f"{k} {k} {k + 1}\n" + "".join(_fmt(row) + "\n" for row in T[k]) for k in range(len(T)))
    elif fmt == "matrix_block":
        txt = "\n".join("".join(_fmt(row) + "\n" for row in T[k]) for k in range(len(T)))
    else:
        raise ValueError(fmt)
    path.write_text(txt)


def _check_run(out, T_wb_true: np.ndarray, scans_base: list[np.ndarray]) -> SessionReader:
    assert [p for p in validate_session(out) if p.severity == "error"] == []
    r = SessionReader(out)
    np.testing.assert_allclose(transform_from_pose(r.poses), T_wb_true, atol=1e-9)
    for k, pb in enumerate(scans_base):
        np.testing.assert_allclose(r.lidar_scan(k)[:, :3], pb, atol=2e-5)
    for kf, k in enumerate(r.keyframe_indices):  # ground truth: the plane in the robot-centric frame
        gt = r.ground_truth_heightmap(kf)
        x, y, z, _, _, yaw = r.poses[k]
        X, Y = gt.cell_centers()
        plane = SLOPE * (x + np.cos(yaw) * X - np.sin(yaw) * Y) - z
        m = np.isfinite(gt.elevation)
        assert m.sum() > 300 and np.abs(gt.elevation[m] - plane[m]).max() < SLOPE * 0.1 * 0.75 + 2e-3
    return r


@pytest.mark.parametrize("fmt", ["tum", "xyzq", "kitti", "matrix_line", "log", "matrix_block"])
def test_each_pose_format(tmp_path, fmt):
    T = transform_from_pose(POSES)
    scans = _plane_scans(T)
    _write_bins(tmp_path / "c", scans)
    pf = tmp_path / f"poses_{fmt}.txt"
    _write_poses(pf, fmt, T)
    got = read_pose_file(pf)
    assert got.fmt == fmt and np.allclose(got.T, T, atol=1e-9)
    r = _check_run(import_clouds(tmp_path / "c", tmp_path / "s", poses=pf, map_config=MC, name=fmt), T, scans)
    if fmt == "tum":
        np.testing.assert_array_equal(r.timestamps, np.round((100 + 0.1 * np.arange(4)) * 1e9).astype(np.int64))
    else:
        np.testing.assert_array_equal(r.timestamps, np.arange(4) * 100_000_000)
    assert r.manifest["source"]["pose_format"] == fmt and r.manifest["source"]["warnings"] == []


@pytest.mark.parametrize("up", ["y", "-y"])
def test_y_up_worlds_and_optical_sensors(tmp_path, up):
    """Camera poses (optical frame: x right, y down, z forward) in a y-up / y-down world, as
    Open3D and KITTI write them: --up and --sensor-axes rdf give back the z-up base_link poses."""
    T_wb = transform_from_pose(POSES)
    T_wc = T_wb @ OPTICAL_FORWARD  # camera looking forward
    scans_cam = _plane_scans(T_wc)
    _write_bins(tmp_path / "c", scans_cam)
    T_file = invert(up_axis_rotation(up)) @ T_wc  # what the dataset wrote
    pf = tmp_path / "poses.txt"
    _write_poses(pf, "kitti", T_file)
    base = [p @ OPTICAL_FORWARD[:3, :3].T for p in scans_cam]
    _check_run(import_clouds(tmp_path / "c", tmp_path / "s", poses=pf, up=up, sensor_axes="rdf", map_config=MC), T_wb, base)
    with pytest.raises(ImporterError, match="--up: expected z, y or -y, found 'x'"):
        import_clouds(tmp_path / "c", tmp_path / "s", poses=pf, up="x", name="bad")


def test_pose_folder_single_file_and_missing_poses(tmp_path):
    T = transform_from_pose(POSES)
    scans = _plane_scans(T)
    names = _write_bins(tmp_path / "c", scans)
    (tmp_path / "p").mkdir()
    for k, nm in enumerate(names[:3]):  # per-scan 4 x 4 files; the 4th scan has none
        _write_poses(tmp_path / "p" / (Path(nm).stem + ".txt"), "matrix_block", T[k:k + 1])
    out = import_clouds(tmp_path / "c", tmp_path / "s", poses=tmp_path / "p", map_config=MC, name="folder")
    r = _check_run(out, T[:3], scans[:3])
    warn = r.manifest["source"]["warnings"]
    assert len(warn) == 1 and "1 file(s) without a pose file" in warn[0] and "000003" in warn[0]
    # one cloud file with a one-pose file
    one = tmp_path / "one.txt"
    _write_poses(one, "kitti", T[2:3])
    _check_run(import_clouds(tmp_path / "c" / names[2], tmp_path / "s", poses=one, map_config=MC, name="single"), T[2:3], scans[2:3])
    # a CSV that lists 3 of the 4 files: the 4th is named in a warning, not skipped silently
    q = rpy_to_quat_xyzw(POSES[:, 3], POSES[:, 4], POSES[:, 5])
    csvp = tmp_path / "p.csv"
    csvp.write_text("".join(f"{names[k]},{k},{_fmt(POSES[k, :3]).replace(' ', ',')},{','.join(map(str, q[k]))}\n" for k in range(3)))
    r = SessionReader(import_clouds(tmp_path / "c", tmp_path / "s", poses=csvp, map_config=MC, name="csv"))
    assert r.n_frames == 3 and "000003.bin" in r.manifest["source"]["warnings"][0]
    with pytest.raises(ImporterError, match=r"expected one pose per cloud file \(4 in .*\), found 3 poses \(kitti\)"):
        _write_poses(tmp_path / "three.txt", "kitti", T[:3])
        import_clouds(tmp_path / "c", tmp_path / "s", poses=tmp_path / "three.txt", name="bad")


@pytest.mark.parametrize("text, message", [
    ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 2 0\n", r"p.txt: line 2: expected a rotation matrix"),
    ("1 2 3\n", r"found lines of \[3\] numbers"),
    ("0.1 0 0 0 0 0 0 2\n", "expected a unit quaternion"),
    ("0 0 0 1\n0 1 0 0\n", r"line 1: expected 4 lines of 4 numbers"),
])
def test_pose_file_bad_input(tmp_path, text, message):
    p = tmp_path / "p.txt"
    p.write_text(text)
    with pytest.raises(ImporterError, match=message):
        read_pose_file(p)


def test_single_scan_at_the_sensor_origin(tmp_path):
    """A KITTI .bin without poses: the robot at (0, 0, 0), the points as they are (not re-centred on
    their bounding box); the (0, 0, 0) padding dropped by min_range is counted."""
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(2, 12, 3000), rng.uniform(-4, 8, 3000), np.full(3000, -0.5)])
    pad = np.zeros((25, 3))
    _write_bins(tmp_path, [np.vstack([pts, pad])], ["scan.bin"])
    r = SessionReader(import_clouds(tmp_path / "scan.bin", tmp_path / "s", map_config=MapConfig(min_range=0.3)))
    np.testing.assert_array_equal(r.poses, np.zeros((1, 6)))
    np.testing.assert_allclose(r.lidar_scan(0)[:, :3], pts, atol=1e-6)
    src = r.manifest["source"]
    assert src["frame"].startswith("sensor at the origin") and src["counts"]["points_at_origin_dropped"] == 25
    gt = r.ground_truth_heightmap(0)
    v = gt.sample(pts[:, :2], mode="nearest")
    assert np.nanmax(np.abs(v + 0.5)) < 1e-6  # the ground under the sensor at -0.5 m
    # a PCD with a VIEWPOINT is placed there
    vp = tmp_path / "vp.pcd"
    hdr = f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 1 2 0.5 1 0 0 0\nPOINTS {len(pts)}\nDATA ascii\n"
    vp.write_text(hdr + "".join(f"{a:.6f} {b:.6f} {c:.6f}\n" for a, b, c in pts))
    r = SessionReader(import_clouds(vp, tmp_path / "s"))
    np.testing.assert_allclose(r.poses[0], [1, 2, 0.5, 0, 0, 0], atol=1e-12)


def test_folder_of_scans_without_poses_warns(tmp_path):
    T = transform_from_pose(POSES[:2])
    _write_bins(tmp_path / "c", _plane_scans(T))
    r = SessionReader(import_clouds(tmp_path / "c", tmp_path / "s", map_config=MapConfig(ceiling=None)))
    warn = r.manifest["source"]["warnings"]
    assert len(warn) == 1 and "2 cloud files of c merged without poses" in warn[0] and "give --poses" in warn[0]
    from typer.testing import CliRunner

    from terrainstudio.cli import app

    res = CliRunner().invoke(app, ["import", "clouds", str(tmp_path / "c"), "--out", str(tmp_path / "s2"), "--no-progress"])
    assert res.exit_code == 0 and "warning: 2 cloud files of c merged without poses" in res.output
