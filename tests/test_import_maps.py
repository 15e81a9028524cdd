"""Keyframe heightmaps (doc 000 sec. IV-A) built from world DEMs: against build_dem, against the
old per-keyframe binning, no future measurement in the sparse input, per-scan ceiling."""

from __future__ import annotations

import numpy as np
import pytest

from terrainstudio.core.dem import build_dem
from terrainstudio.sessions import SessionReader
from terrainstudio.sessions.importers.bag import BagImportConfig, import_bag
from terrainstudio.sessions.importers.geometry import transform_from_pose
from terrainstudio.sessions.importers.maps import MapConfig, ScanAccumulator, WorldGrid, keyframe_maps, select_keyframes
from terrainstudio.testing.synthetic_bag import write_synthetic_bag


def reference_maps(scans, scan_t, scan_z, t_k, pose_k, cfg: MapConfig):
    """The previous definition, brute force: per keyframe, every point of the run into the
    robot-centric frame at the keyframe and binned there by build_dem (ceiling per point relative
    to the robot z of its scan). Returns (sparse, ground_truth) Heightmaps."""
    counts = np.array([len(s) for s in scans])
    pts = np.concatenate(scans).astype(np.float64)
    rz = np.repeat(np.asarray(scan_z, float), counts)
    x, y, z, _, _, yaw = pose_k
    c, s = np.cos(yaw), np.sin(yaw)
    d = pts - [x, y, z]
    local = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]])
    kw = dict(resolution=cfg.resolution, shape=cfg.shape, frame="base_link", ceiling=cfg.ceiling, statistic=cfg.statistic)
    gt = build_dem(local, robot_z=rz - z, **kw)
    n = int(counts[: int(np.searchsorted(scan_t, t_k, side="right"))].sum())
    sparse = build_dem(local[:n], robot_z=rz[:n] - z, **kw)
    return sparse, gt


def _compare(new, ref):
    """Height errors on the cells known in both, and the relative difference of the number of known
    cells. (Which cells are known at the ragged edge of a sparse cover differs by resampling: a point
    near a cell border falls into a different rotated cell; how many does not.)"""
    a, b = new.elevation, ref.elevation
    both = np.isfinite(a) & np.isfinite(b)
    err = np.abs(a[both] - b[both])
    na, nb = np.isfinite(a).sum(), np.isfinite(b).sum()
    return err, abs(na - nb) / max(nb, 1)


# ----------------------------------------------------------------------------------- world grid
@pytest.mark.parametrize("statistic", ["max", "mean", "upper"])
def test_world_grid_window_equals_build_dem(statistic):
    """Accumulated in three batches across tile borders == build_dem of all points at once."""
    rng = np.random.default_rng(3)
    res = 0.1
    pts = np.column_stack([rng.uniform(-20, 20, 30000), rng.uniform(-15, 25, 30000), rng.normal(0, 0.3, 30000)])
    zmax = rng.uniform(-0.2, 0.4, len(pts))  # per-point ceiling
    g = WorldGrid(res, offset=(0.05, 0.05))
    for part in np.array_split(np.arange(len(pts)), 3):
        g.add(pts[part], zmax[part])
    n0, m0, h, w = -190, -140, 350, 370  # cells; spans several 128-cell tiles and negative indices
    win = g.window(n0, m0, h, w, statistic)
    ref = build_dem(pts, res, (h, w), center=win.center, ceiling=0.0, robot_z=zmax, statistic=statistic)
    np.testing.assert_array_equal(win.layers["count"], ref.layers["count"])
    np.testing.assert_allclose(win.elevation, ref.elevation, atol=1e-5, equal_nan=True)
    assert np.isnan(win.elevation).sum() == (ref.layers["count"] == 0).sum()


def test_world_grid_keep_tiles_bounds_memory():
    g = WorldGrid(0.1, keep_tiles={int(k) for k in WorldGrid(0.1).tiles_for_window(0, 0, 10, 10)})
    far = np.array([[1000.0, 1000.0, 0.0], [0.2, 0.3, 1.0]])
    assert g.add(far) == 1 and g.n_tiles == 1


# ------------------------------------------------------------------- against the old definition
def _rough_run(n_scans=12, seed=0):
    """A robot driving and turning over bumpy ground; scans of 6000 points in the world."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_scans, dtype=np.int64) * 500_000_000
    s = np.arange(n_scans) * 0.8
    yaw = 0.25 * np.arange(n_scans)
    x, y = 3.0 + np.cumsum(np.cos(yaw)) * 0.8, -2.0 + np.cumsum(np.sin(yaw)) * 0.8
    ground = lambda gx, gy: 0.2 * np.sin(1.3 * gx) * np.cos(0.9 * gy) + 0.05 * gx  # noqa: E731
    poses = np.column_stack([x, y, ground(x, y) + 0.4, np.zeros(n_scans), np.zeros(n_scans), yaw])
    scans = []
    for k in range(n_scans):
        r, a = rng.uniform(0.5, 10, 6000), rng.uniform(-np.pi, np.pi, 6000)
        gx, gy = x[k] + r * np.cos(a), y[k] + r * np.sin(a)
        gz = ground(gx, gy) + rng.normal(0, 0.01, 6000)
        tall = rng.random(6000) < 0.02  # a few overhanging points above the ceiling
        gz[tall] += 3.0
        scans.append(np.column_stack([gx, gy, gz]))
    del s
    return t, poses, scans


@pytest.mark.parametrize("statistic", ["max", "upper"])
def test_new_maps_match_per_keyframe_binning(statistic):
    """Heights agree with the old per-keyframe binning within the cell size (documented:
    |dh| <= 0.1 m for 99.5 % of cells, median < 1 cm); the number of known cells within 2 %."""
    t, poses, scans = _rough_run()
    cfg = MapConfig(resolution=0.1, shape=(128, 160), ceiling=1.5, statistic=statistic, keyframe_spacing=1.5).check()
    acc = ScanAccumulator(poses[0, :3] + [0.3, -0.2, 0.1])  # origin off the first pose: any origin works
    for k, pw in enumerate(scans):
        acc.add(int(t[k]), pw, robot_z=poses[k, 2])
    kfs = select_keyframes(t, poses, cfg)
    assert len(kfs) >= 4
    got = list(keyframe_maps(acc, t, poses, kfs, cfg))
    assert [k for k, _, _ in got] == kfs.tolist()
    for k, sparse, gt in got:
        ref_sparse, ref_gt = reference_maps(scans, t, poses[:, 2], t[k], poses[k], cfg)
        for new, ref in ((sparse, ref_sparse), (gt, ref_gt)):
            assert new.frame == "base_link" and new.shape == cfg.shape
            err, cover = _compare(new, ref)
            assert len(err) > 2000
            assert np.median(err) < 0.01 and np.percentile(err, 99.5) <= cfg.resolution and err.max() < 0.3, (k, np.percentile(err, [50, 99.5, 100]))
            assert cover < 0.02, (k, cover)
            # the ceiling was removed: no cell holds the +3 m overhangs
            assert np.nanmax(new.elevation) < 1.5
        # sparse input never knows more than the ground truth
        assert np.all(np.isfinite(gt.elevation)[np.isfinite(sparse.elevation)])


def test_sparse_input_holds_no_future_measurement():
    """Scan i puts only height i (in its own stripe of the world): the sparse map at a keyframe
    holds no height from a scan after it, and knows none of those stripes; the ground truth does."""
    n = 8
    t = np.arange(n, dtype=np.int64) * 1_000_000_000
    poses = np.column_stack([np.arange(n) * 1.0, np.zeros(n), np.zeros(n), np.zeros((n, 2)), np.full(n, 0.3)])
    acc = ScanAccumulator([0.0, 0.0, 0.0])
    rng = np.random.default_rng(0)
    for i in range(n):
        xy = np.column_stack([rng.uniform(i - 0.5, i + 0.5, 3000), rng.uniform(-4, 4, 3000)])
        acc.add(int(t[i]), np.column_stack([xy, np.full(3000, 0.1 * i)]), robot_z=0.0)
    cfg = MapConfig(resolution=0.1, shape=(200, 200), ceiling=None, keyframe_every_s=2.0).check()
    kfs = select_keyframes(t, poses, cfg)
    assert kfs.tolist() == [0, 2, 4, 6]
    for k, sparse, gt in keyframe_maps(acc, t, poses, kfs, cfg):
        h = sparse.elevation + poses[k, 2]  # back to world heights
        assert np.nanmax(h) <= 0.1 * k + 1e-6
        # cells of later stripes (x world > k + 0.6) are unknown in the sparse input, known in the GT
        X, Y = sparse.cell_centers()
        xw = poses[k, 0] + np.cos(0.3) * X - np.sin(0.3) * Y
        yw = np.sin(0.3) * X + np.cos(0.3) * Y
        later = (xw > k + 0.65) & (xw < n - 0.65) & (np.abs(yw) < 3.9)
        assert not np.isfinite(sparse.elevation[later]).any()
        assert np.isfinite(gt.elevation[later]).mean() > 0.5
        assert np.nanmax(gt.elevation + poses[k, 2]) == pytest.approx(0.1 * (n - 1), abs=1e-5)


def test_ceiling_is_relative_to_the_robot_at_each_scan():
    """A robot climbing 3 m: the ceiling of each scan follows the robot height at that scan."""
    t = np.array([0, 1_000_000_000], np.int64)
    poses = np.array([[0.0, 0, 0.0, 0, 0, 0], [0.0, 0, 3.0, 0, 0, 0]])
    acc = ScanAccumulator([0.0, 0.0, 0.0])
    acc.add(0, np.array([[1.05, 0.05, 2.5], [2.05, 0.05, 0.5]]), robot_z=0.0)  # 2.5 > 0 + 2: dropped
    acc.add(int(t[1]), np.array([[3.05, 0.05, 4.5]]), robot_z=3.0)  # 4.5 <= 3 + 2: kept
    cfg = MapConfig(resolution=0.1, shape=(100, 100), ceiling=2.0, keyframe_every_s=0.5).check()
    (_, _, gt0), (_, _, gt1) = keyframe_maps(acc, t, poses, [0, 1], cfg)
    v0 = gt0.sample(np.array([[1.05, 0.05], [2.05, 0.05], [3.05, 0.05]]), mode="nearest")
    assert np.isnan(v0[0]) and v0[1] == pytest.approx(0.5) and v0[2] == pytest.approx(4.5)
    v1 = gt1.sample(np.array([[3.05, 0.05]]), mode="nearest")
    assert v1[0] == pytest.approx(1.5)  # re-referenced to the robot at keyframe 1


def test_bag_import_matches_per_keyframe_binning(tmp_path):
    """On a small generated bag over bumpy ground: the imported keyframes against the old-style
    binning of the session's own scans (points back in the world with the stored poses)."""
    path = tmp_path / "bumps.bag"
    write_synthetic_bag(path, "ros1", duration_s=3.0, cloud_points=3000, bumps=0.15, image_hz=1.0)
    cfg = MapConfig(shape=(160, 160), keyframe_spacing=1.0)
    out = import_bag(path, tmp_path / "s", BagImportConfig(name="bumps", map=cfg))
    r = SessionReader(out)
    T = transform_from_pose(r.poses)
    frames = r.lidar_frames
    scans = [r.lidar_scan(int(k))[:, :3].astype(np.float64) @ T[k, :3, :3].T + T[k, :3, 3] for k in frames]
    scan_t, scan_z = r.timestamps[frames], r.poses[frames, 2]  # clouds at odometry stamps
    assert len(r.keyframe_indices) >= 3
    for kf, k in enumerate(r.keyframe_indices):
        ref_sparse, ref_gt = reference_maps(scans, scan_t, scan_z, r.timestamps[k], r.poses[k], cfg.check())
        for new, ref in ((r.input_heightmap(kf), ref_sparse), (r.ground_truth_heightmap(kf), ref_gt)):
            err, cover = _compare(new, ref)
            assert np.median(err) < 0.01 and np.percentile(err, 99.5) <= 0.1, np.percentile(err, [50, 99.5, 100])
            assert cover < 0.02, cover


def test_crop_sampler_equals_crop_robot_centric():
    """The numpy crop used per keyframe == Heightmap.crop_robot_centric (bilinear elevation,
    nearest count), then masked where the world cell under the centre is empty."""
    from terrainstudio.core.heightmap import Heightmap
    from terrainstudio.sessions.importers.maps import _CropSampler

    rng = np.random.default_rng(5)
    elev = rng.normal(0, 0.3, (90, 110)).astype(np.float32)
    count = rng.integers(0, 3, (90, 110)).astype(np.int32)
    elev[count == 0] = np.nan
    win = Heightmap({"elevation": elev, "count": count}, 0.1, (12.35, -3.05), "map")
    for x, y, z, yaw in ((12.3, -3.0, 0.4, 0.0), (12.9, -2.1, -0.2, 2.3), (11.0, -4.0, 1.0, -0.7)):
        ref = win.crop_robot_centric(x, y, z, yaw, shape=(64, 72), resolution=0.1, layers=["elevation", "count"])
        got = _CropSampler(win, x, y, z, yaw, (64, 72), 0.1).crop(win)
        np.testing.assert_array_equal(got.layers["count"], ref.layers["count"])
        want = ref.elevation.copy()
        want[ref.layers["count"] == 0] = np.nan
        np.testing.assert_allclose(got.elevation, want, atol=1e-6, equal_nan=True)
        assert np.isfinite(got.elevation).sum() > 1000
