"""`import rgbd`: colour + depth folders in the TUM, millimetre PNG / PGM, SUN RGB-D and NYU raw
conventions, paired by name, TUM lists or an association file, with intrinsics from a file or
flags and poses from trajectory files; the tilt derived from the camera pose (issue 20 point 4)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from terrainstudio.cli import app
from terrainstudio.core.rotations import rpy_to_matrix
from terrainstudio.sessions import SessionReader, validate_session
from terrainstudio.sessions.importers import ImporterError
from terrainstudio.sessions.importers.geometry import OPTICAL_FORWARD, _matrix_to_wxyz
from terrainstudio.sessions.importers.rgbd import decode_depth, import_rgbd, read_intrinsics

H, W = 60, 80
K = np.array([[70.0, 0, 39.5], [0, 70.0, 29.5], [0, 0, 1]])
TILTS = np.radians([-30.0, -20.0, -45.0])


def _camera_poses() -> np.ndarray:
    """Cameras 1 m above the ground z = 0, looking forward and down by TILTS (z-up world)."""
    T = np.tile(np.eye(4), (len(TILTS), 1, 1))
    for k, tl in enumerate(TILTS):
        T[k, :3, :3] = rpy_to_matrix(0.0, -tl, 0.3 * k) @ OPTICAL_FORWARD[:3, :3]
        T[k, :3, 3] = [0.5 * k, 0.1 * k, 1.0]
    return T


def _ground_depth(T_wc: np.ndarray) -> np.ndarray:
    v, u = np.mgrid[0:H, 0:W].astype(float)
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ T_wc[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -T_wc[2, 3] / ray[..., 2]
    s[~(s > 0) | (s > 8.0)] = np.nan
    return s.astype(np.float32)


def _encode(d: np.ndarray, fmt: str) -> np.ndarray:
    ok = np.isfinite(d)
    if fmt == "tum":
        return np.where(ok, np.round(np.nan_to_num(d) * 5000), 0).astype(np.uint16)
    mm = np.where(ok, np.round(np.nan_to_num(d) * 1000), 0).astype(np.uint16)
    if fmt == "mm":
        return mm
    if fmt == "sun":  # SUN RGB-D stores the millimetres with their bits rotated left by 3
        return ((mm << 3) | (mm >> 13)).astype(np.uint16)
    if fmt == "nyu_raw":  # NYU raw: disparity units, byte-swapped on disk
        raw = np.where(ok, np.round(1092.5 - 351.3 / np.where(ok, d, 1.0)), 2047).astype(np.uint16)
        return raw.byteswap()
    raise ValueError(fmt)


def _dataset(root: Path, fmt: str, layout: str, depth_suffix: str = ".png") -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
    T = _camera_poses()
    rng = np.random.default_rng(0)
    rgbs, depths = [], []
    names = []
    for k in range(len(T)):
        rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        d = _ground_depth(T[k])
        rgbs.append(rgb)
        depths.append(d)
        stamp = 1305031102.1 + 0.1 * k
        if layout == "tum":
            c, dp = f"rgb/{stamp:.6f}.png", f"depth/{stamp + 0.004:.6f}.png"
        else:
            c, dp = f"color/rgb_{k + 1:04d}.png", f"depth/depth_{k + 1:04d}{depth_suffix}"
        (root / c).parent.mkdir(parents=True, exist_ok=True)
        (root / dp).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / c), rgb[..., ::-1])
        cv2.imwrite(str(root / dp), _encode(d, fmt))
        names.append((stamp, c, stamp + 0.004, dp))
    q = _matrix_to_wxyz(T[:, :3, :3])
    if layout == "tum":
        (root / "rgb.txt").write_text("# timestamp filename\n" + "".join(f"{a:.6f} {c}\n" for a, c, _, _ in names))
        (root / "depth.txt").write_text("# timestamp filename\n" + "".join(f"{b:.6f} {dp}\n" for _, _, b, dp in names))
        (root / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "".join(
            f"{names[k][0] + 0.001:.6f} {T[k, 0, 3]} {T[k, 1, 3]} {T[k, 2, 3]} {q[k, 1]} {q[k, 2]} {q[k, 3]} {q[k, 0]}\n" for k in range(len(T))))
        (root / "assoc.txt").write_text("".join(f"{a:.6f} {c} {b:.6f} {dp}\n" for a, c, b, dp in names[:2]))
    else:
        (root / "poses.txt").write_text("".join(" ".join(repr(float(v)) for v in T[k, :3, :].ravel()) + "\n" for k in range(len(T))))
    return T, rgbs, depths


def _check(out, T, rgbs, depths, tol_of=lambda d: 1.5e-3):
    assert [p for p in validate_session(out) if p.severity == "error"] == []
    r = SessionReader(out)
    cam = r.camera("rgbd")
    np.testing.assert_allclose(cam.K, K)
    np.testing.assert_allclose(r.camera_tilt("rgbd"), TILTS[: len(r.camera_frames("rgbd"))], atol=1e-6)
    for m in range(len(r.camera_frames("rgbd"))):
        np.testing.assert_array_equal(r.image("rgbd", m), rgbs[m])
        got, want = r.depth("rgbd", m), depths[m]
        assert np.array_equal(np.isfinite(got), np.isfinite(want))
        ok = np.isfinite(want)
        assert np.all(np.abs(got[ok] - want[ok]) <= tol_of(want[ok])), np.abs(got[ok] - want[ok]).max()
        # base_link is the camera turned to x forward: its pitch is minus the tilt
        assert r.poses[m, 4] == pytest.approx(-TILTS[m], abs=1e-9)
        np.testing.assert_allclose(r.poses[m, :3], T[m, :3, 3], atol=1e-9)
    return r


def test_tum_layout_groundtruth_and_associations(tmp_path):
    T, rgbs, depths = _dataset(tmp_path, "tum", "tum")
    out = import_rgbd(tmp_path, tmp_path / "s", poses=tmp_path / "groundtruth.txt", fx=70.0, cx=39.5, cy=29.5)
    r = _check(out, T, rgbs, depths)  # 1/5000 m quantisation, then the session's millimetres
    src = r.manifest["source"]
    assert src["depth_format"] == "tum" and "TUM rgb.txt" in src["pairs"] and src["tilt"].startswith("from the camera poses")
    np.testing.assert_allclose(r.timestamps * 1e-9, 1305031102.1 + 0.1 * np.arange(3), atol=1e-6)
    r2 = SessionReader(import_rgbd(tmp_path, tmp_path / "s", associations=tmp_path / "assoc.txt", depth_format="tum", fx=70.0, cx=39.5, cy=29.5, poses=tmp_path / "groundtruth.txt", name="assoc"))
    assert len(r2.camera_frames("rgbd")) == 2 and "association file" in r2.manifest["source"]["pairs"]


@pytest.mark.parametrize("fmt, suffix", [("mm", ".png"), ("mm", ".pgm"), ("sun", ".png"), ("nyu_raw", ".pgm")])
def test_depth_conventions_by_name(tmp_path, fmt, suffix):
    T, rgbs, depths = _dataset(tmp_path, fmt, "names", suffix)
    (tmp_path / "K.txt").write_text("70 0 39.5\n0 70 29.5\n0 0 1\n")
    out = import_rgbd(tmp_path, tmp_path / "s", depth_format=fmt, intrinsics=tmp_path / "K.txt", poses=tmp_path / "poses.txt", name=fmt)
    # NYU's disparity steps grow with the square of the depth (d^2 / 351.3 per unit, half of it rounding)
    tol = (lambda d: d**2 / 351.3 / 2 + 1e-3) if fmt == "nyu_raw" else (lambda d: 1e-3 + 1e-6)
    r = _check(out, T, rgbs, depths, tol)
    assert r.manifest["source"]["pairs"] == "by name (color / depth)"


def test_decode_depth_matches_the_formulas():
    v = np.array([[0, 5000, 12345]], np.uint16)
    np.testing.assert_allclose(decode_depth(v, "tum"), [[np.nan, 1.0, 2.469]], rtol=1e-6)
    np.testing.assert_allclose(decode_depth(v, "mm"), [[np.nan, 5.0, 12.345]], rtol=1e-6)
    np.testing.assert_allclose(decode_depth(v, "scale", 1e-4), [[np.nan, 0.5, 1.2345]], rtol=1e-6)
    rot = ((v << 3) | (v >> 13)).astype(np.uint16)
    np.testing.assert_allclose(decode_depth(rot, "sun"), [[np.nan, 5.0, 12.345]], rtol=1e-6)
    raw = np.array([[2047, 900, 1000]], np.uint16).byteswap()
    np.testing.assert_allclose(decode_depth(raw, "nyu_raw"), [[np.nan, 351.3 / 192.5, 351.3 / 92.5]], rtol=1e-6)


def test_intrinsics_files(tmp_path):
    (tmp_path / "a.txt").write_text("525 526 319.5 239.5")
    (tmp_path / "b.json").write_text(json.dumps({"width": 640, "height": 480, "intrinsic_matrix": [525, 0, 0, 0, 526, 0, 319.5, 239.5, 1]}))
    (tmp_path / "c.yaml").write_text("camera_matrix:\n  rows: 3\n  cols: 3\n  data: [525, 0, 319.5, 0, 526, 239.5, 0, 0, 1]\n")
    (tmp_path / "d.json").write_text(json.dumps({"fx": 525, "fy": 526, "cx": 319.5, "cy": 239.5}))
    for f in ("a.txt", "b.json", "c.yaml", "d.json"):
        assert read_intrinsics(tmp_path / f) == (525.0, 526.0, 319.5, 239.5), f
    (tmp_path / "e.txt").write_text("1 2 3")
    with pytest.raises(ImporterError, match="expected 4 numbers .* found 3 numbers"):
        read_intrinsics(tmp_path / "e.txt")


def test_without_poses_tilt_flag_and_errors(tmp_path):
    _, rgbs, _ = _dataset(tmp_path, "mm", "names")
    r = SessionReader(import_rgbd(tmp_path, tmp_path / "s", depth_format="mm", fx=70.0, tilt_deg=-35.0))
    np.testing.assert_allclose(r.camera_tilt("rgbd"), np.radians(-35.0))
    np.testing.assert_allclose(r.camera("rgbd").K, [[70, 0, (W - 1) / 2], [0, 70, (H - 1) / 2], [0, 0, 1]])
    with pytest.raises(ImporterError, match="intrinsics: expected --intrinsics FILE or --fx"):
        import_rgbd(tmp_path, tmp_path / "s", depth_format="mm", name="x")
    res = CliRunner().invoke(app, ["import", "rgbd", str(tmp_path / "color"), "--out", str(tmp_path / "s"), "--fx", "70"])
    assert res.exit_code == 2 and "expected a colour folder" in res.output
    res = CliRunner().invoke(app, ["import", "rgbd", str(tmp_path), "--out", str(tmp_path / "s"), "--fx", "70", "--depth-format", "mm", "--poses", str(tmp_path / "poses.txt"), "--name", "cli", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert np.isfinite(SessionReader(tmp_path / "s" / "cli").camera_tilt("rgbd")).all()


def test_kinect_frames_of_realdata(realdata, tmp_path):
    """slambook's three Kinect frames (millimetre PGM, fx 518 fy 519 cx 325.5 cy 253.5, pose.txt
    of five camera poses in a y-down world)."""
    d = realdata / "rgbd_kinect"
    if not d.is_dir():
        pytest.skip("rgbd_kinect absent")
    out = import_rgbd(d, tmp_path, depth_format="mm", fx=518.0, fy=519.0, cx=325.5, cy=253.5, poses=d / "pose.txt", up="-y", name="kinect")
    assert [p for p in validate_session(out) if p.severity == "error"] == []
    r = SessionReader(out)
    src = r.manifest["source"]
    assert src["counts"]["images"] == 3 and any("5 poses in pose.txt for 3 files" in w for w in src["warnings"])
    assert src["counts"]["depth_known_fraction"] > 0.5
    dep = r.depth("rgbd", 0)
    assert 1.0 < np.nanmedian(dep) < 5.0 and np.nanmax(dep) <= 9.823 + 1e-3
    tilt = np.degrees(r.camera_tilt("rgbd"))
    assert np.all(np.abs(tilt) < 30), tilt  # a hand-held camera in a room, near level


def test_kinect_frames_make_a_holds_dataset_without_tilt(realdata, tmp_path):
    """Painted real images give doc 004 patches with the tilt derived from the poses (no --tilt)."""
    from terrainstudio.labels.patches_dataset import DatasetRequest, build_session_dataset
    from terrainstudio.workspace import Workspace

    d = realdata / "rgbd_kinect"
    if not d.is_dir():
        pytest.skip("rgbd_kinect absent")
    import_rgbd(d, tmp_path, depth_format="mm", fx=518.0, fy=519.0, cx=325.5, cy=253.5, poses=d / "pose.txt", up="-y", name="kinect")
    ws = Workspace(tmp_path)
    try:
        hs = ws.hold_store
        hs.add_stroke("kinect", "rgbd", 0, (480, 640), "brush", 1, 20.0, np.array([[100, 400], [500, 420]]))
        r = ws.reader("kinect")
        ps = build_session_dataset(r, DatasetRequest(source="painted"), hs, "kinect")  # default_tilt None: a missing tilt would raise
        assert len(ps.tilt) > 0 and np.allclose(ps.tilt, r.camera_tilt("rgbd")[0], atol=1e-6)
    finally:
        ws.close()
