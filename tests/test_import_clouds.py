"""Cloud-file import (PCD, PLY, LAS/LAZ, KITTI .bin + poses CSV), raster import, and their bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from terrainstudio.sessions import SessionReader, validate_session
from terrainstudio.sessions.importers import ImporterError
from terrainstudio.sessions.importers.clouds import import_clouds, read_cloud, read_poses_csv
from terrainstudio.sessions.importers.geometry import invert, transform_from_pose
from terrainstudio.sessions.importers.maps import MapConfig
from terrainstudio.sessions.importers.raster import import_dem, read_raster


def _write_pcd(path: Path, pts: np.ndarray, fields=("x", "y", "z")) -> None:
    hdr = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS " + " ".join(fields) + "\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\nDATA ascii\n"
    )
    path.write_text(hdr + "\n".join(" ".join(f"{v:.6f}" for v in p) for p in pts[:, :3]) + "\n")


def _write_ply(path: Path, pts: np.ndarray) -> None:
    hdr = f"ply\nformat ascii 1.0\nelement vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    path.write_text(hdr + "\n".join(" ".join(f"{v:.6f}" for v in p) for p in pts[:, :3]) + "\n")


def _write_las(path: Path, pts: np.ndarray, cls: np.ndarray) -> None:
    import laspy

    hdr = laspy.LasHeader(point_format=3, version="1.2")
    hdr.scales = np.array([0.001, 0.001, 0.001])
    hdr.offsets = pts[:, :3].min(0)
    las = laspy.LasData(hdr)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    las.intensity = np.arange(len(pts), dtype=np.uint16)
    las.classification = cls.astype(np.uint8)
    las.write(str(path))


@pytest.fixture()
def cloud_run(tmp_path):
    """Four scans of the plane z = 0.05 x (world) in four formats, with known poses."""
    rng = np.random.default_rng(0)
    folder = tmp_path / "clouds"
    folder.mkdir()
    poses = np.array([[0.0, 0.0, 0.3, 0.0, 0.0, 0.0], [1.0, 0.1, 0.35, 0.0, -0.05, 0.1], [2.0, 0.3, 0.4, 0.01, -0.05, 0.2], [3.0, 0.6, 0.45, 0.0, -0.05, 0.3]])
    names = ["s0.pcd", "s1.ply", "s2.bin", "s3.las"]
    sensor = []
    for k, (nm, pose) in enumerate(zip(names, poses)):
        gx = pose[0] + rng.uniform(-5, 5, 500)
        gy = pose[1] + rng.uniform(-5, 5, 500)
        pw = np.column_stack([gx, gy, 0.05 * gx])
        Tbw = invert(transform_from_pose(pose))
        pb = pw @ Tbw[:3, :3].T + Tbw[:3, 3]
        pb = pb[np.linalg.norm(pb, axis=1) >= 0.3]
        sensor.append(pb)
        p = folder / nm
        if nm.endswith(".pcd"):
            _write_pcd(p, pb)
        elif nm.endswith(".ply"):
            _write_ply(p, pb)
        elif nm.endswith(".bin"):
            np.column_stack([pb, np.full(len(pb), 7.0)]).astype(np.float32).tofile(p)
        else:
            _write_las(p, pb, np.full(len(pb), 2))
    csvp = tmp_path / "poses.csv"
    lines = ["file,t,x,y,z,roll,pitch,yaw"] + [f"{nm},{0.5 * k},{','.join(repr(float(v)) for v in pose)}" for k, (nm, pose) in enumerate(zip(names, poses))]
    csvp.write_text("\n".join(lines) + "\n")
    return folder, csvp, poses, sensor


def test_clouds_roundtrip(cloud_run, tmp_path):
    folder, csvp, poses, sensor = cloud_run
    out = import_clouds(folder, tmp_path / "s", poses=csvp, map_config=MapConfig(keyframe_spacing=1.5))
    assert [p for p in validate_session(out) if p.severity == "error"] == []
    r = SessionReader(out)
    np.testing.assert_allclose(r.poses, poses, atol=1e-12)
    np.testing.assert_array_equal(r.timestamps, np.arange(4) * 500_000_000)
    for k, pb in enumerate(sensor):
        scan = r.lidar_scan(k)
        tol = 1e-3 if k == 3 else 2e-5  # LAS stores millimetres; PCD/PLY 6 decimals
        np.testing.assert_allclose(scan[:, :3], pb, atol=tol)
    assert np.all(r.lidar_scan(2)[:, 3] == 7.0) and np.isnan(r.lidar_scan(0)[:, 3]).all()
    # ground truth from all scans: the plane in the robot-centric frame
    for kf, k in enumerate(r.keyframe_indices):
        gt = r.ground_truth_heightmap(kf)
        x, y, z, _, _, yaw = poses[k]
        X, Y = gt.cell_centers()
        plane = 0.05 * (x + np.cos(yaw) * X - np.sin(yaw) * Y) - z
        m = np.isfinite(gt.elevation)
        assert m.sum() > 1000
        assert np.abs(gt.elevation[m] - plane[m]).max() < 0.05 * 0.1 * 0.75 + 2e-3


def test_quaternion_poses_and_extrinsics(cloud_run, tmp_path):
    folder, _, poses, sensor = cloud_run
    from terrainstudio.core.rotations import rpy_to_quat_xyzw

    q = rpy_to_quat_xyzw(poses[:, 3], poses[:, 4], poses[:, 5])
    csvq = tmp_path / "q.csv"
    names = ["s0.pcd", "s1.ply", "s2.bin", "s3.las"]
    csvq.write_text("".join(f"{nm},{k},{poses[k, 0]},{poses[k, 1]},{poses[k, 2]},{','.join(map(str, q[k]))}\n" for k, nm in enumerate(names)))
    files, t, p = read_poses_csv(csvq)
    np.testing.assert_allclose(p, poses, atol=1e-9)
    out = import_clouds(folder, tmp_path / "s", poses=csvq, extrinsics=[0.1, 0, 0.2, 0, 0, 0], name="ext")
    r = SessionReader(out)
    np.testing.assert_allclose(r.lidar_scan(0)[:, :3], sensor[0] + [0.1, 0, 0.2], atol=2e-5)


def test_survey_without_poses_and_class_filter(tmp_path):
    rng = np.random.default_rng(1)
    n = 4000
    xy = rng.uniform(0, 20, (n, 2)) + [5e5, 4e6]  # georeferenced eastings / northings
    ground = 100.0 + 0.1 * (xy[:, 0] - 5e5)
    veg = rng.random(n) < 0.3
    z = ground + np.where(veg, 2.0, 0.0)
    las = tmp_path / "survey.las"
    _write_las(las, np.column_stack([xy, z]), np.where(veg, 5, 2))
    out = import_clouds(las, tmp_path / "s", classes=[2], map_config=MapConfig(resolution=0.5, shape=(48, 48), ceiling=None, statistic="mean"))
    r = SessionReader(out)
    assert r.n_frames == 1 and len(r.keyframe_indices) == 1
    gt = r.ground_truth_heightmap(0)
    g = np.column_stack([xy[~veg], ground[~veg]]) - r.poses[0, :3]
    v = gt.sample(g[:, :2], mode="nearest")
    assert np.isfinite(v).all()
    assert np.abs(v - g[:, 2]).max() <= 0.1 * 0.5 + 2e-3  # slope x half... within one cell's change
    assert len(r.lidar_scan(0)) == (~veg).sum()


def test_poses_csv_bad_input(cloud_run, tmp_path):
    folder, _, _, _ = cloud_run
    bad = tmp_path / "bad.csv"
    bad.write_text("file,t,x,y,z,roll,pitch,yaw\ns0.pcd,0,0,0,0,0,0\n")
    with pytest.raises(ImporterError, match=r"bad.csv: line 2: expected 8 columns, found 7"):
        import_clouds(folder, tmp_path / "out", poses=bad)
    bad.write_text("s0.pcd,0,0,0,0,0,0,0,0,0,0\n")
    with pytest.raises(ImporterError, match=r"line 1: expected 8 \(file,t,x,y,z,roll,pitch,yaw\) or 9 .* found 11"):
        read_poses_csv(bad)
    bad.write_text("s0.pcd,0,0,zero,0,0,0,0\n")
    with pytest.raises(ImporterError, match="expected numbers"):
        read_poses_csv(bad)
    bad.write_text("s0.pcd,0,0,0,0,0,0,0\ns1.ply,0,1,0,0,0,0,0\n")
    with pytest.raises(ImporterError, match="distinct times"):
        read_poses_csv(bad)
    bad.write_text("nothere.pcd,0,0,0,0,0,0,0\n")
    with pytest.raises(ImporterError, match="nothere.pcd"):
        import_clouds(folder, tmp_path / "out", poses=bad)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_cloud_files_bad_input(tmp_path):
    p = tmp_path / "noxyz.pcd"
    _write_pcd(p, np.zeros((3, 3)), fields=("a", "b", "c"))
    with pytest.raises(ImporterError, match=r"noxyz.pcd: expected point fields x, y, z, found fields \['a', 'b', 'c'\]"):
        read_cloud(p)
    b = tmp_path / "odd.bin"
    b.write_bytes(b"\0" * 20)
    with pytest.raises(ImporterError, match="multiple of 16"):
        read_cloud(b)
    t = tmp_path / "notply.ply"
    t.write_text("hello\n")
    with pytest.raises(ImporterError, match="PLY"):
        read_cloud(t)
    with pytest.raises(ImporterError, match="suffix"):
        read_cloud(tmp_path / "x.xyz") if (tmp_path / "x.xyz").write_text("1") else None
    (tmp_path / "empty").mkdir()
    with pytest.raises(ImporterError, match="found none"):
        import_clouds(tmp_path / "empty", tmp_path / "out")


def test_raster_png_and_tiff(tmp_path):
    import cv2
    import tifffile

    img = np.zeros((20, 30), np.uint8)  # 20 rows (y), 30 columns (x)
    img[:, 10:] = 100
    img[:, 20:] = 200
    img[0, 0] = 0  # unknown
    png = tmp_path / "steps_51cm.png"
    cv2.imwrite(str(png), img)
    hm = read_raster(png, resolution=0.05)
    assert hm.shape == (30, 20)  # axis 0 along x = image columns
    assert np.isnan(hm.elevation[0, 19])  # image top-left = min x, max y
    np.testing.assert_allclose(hm.elevation[15, 5], 100 / 255 * 0.51, rtol=1e-6)
    np.testing.assert_allclose(hm.elevation[25, 5], 200 / 255 * 0.51, rtol=1e-6)
    out = import_dem(png, tmp_path / "s", resolution=0.05)
    r = SessionReader(out)
    assert r.n_frames == 1 and [p for p in validate_session(out) if p.severity == "error"] == []
    np.testing.assert_array_equal(r.ground_truth_heightmap(0).elevation, hm.elevation)
    tif = tmp_path / "dem.tif"
    data = np.arange(12, dtype=np.float32).reshape(3, 4)
    data[1, 1] = -9999
    tifffile.imwrite(str(tif), data, extratags=[(33550, "d", 3, (2.0, 2.0, 0.0), False), (42113, "s", 0, "-9999", False)])
    hm = read_raster(tif)
    assert hm.resolution == 2.0 and hm.shape == (4, 3) and np.isnan(hm.elevation).sum() == 1
    assert hm.elevation[0, 2] == 0.0  # top-left pixel
    with pytest.raises(ImporterError, match="height range"):
        read_raster(tmp_path / "nohint.png", resolution=0.1) if cv2.imwrite(str(tmp_path / "nohint.png"), img) else None
    with pytest.raises(ImporterError, match="resolution"):
        read_raster(png)
