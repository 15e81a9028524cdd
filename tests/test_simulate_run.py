"""Simulator tests (issue 3 "Must show"): true poses on the support, lidar on grass, no future in the
sparse input, ground-truth coverage, determinism; plus flipper modes, legged signals, the camera."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from terrainstudio.core import rpy_to_matrix
from terrainstudio.core.dem import build_dem
from terrainstudio.sessions import SessionReader, validate_session
from terrainstudio.sessions.simulate.materials import MATERIALS, material_id
from terrainstudio.sessions.simulate.run import SimConfig, power_signal, simulate
from terrainstudio.sessions.simulate.sensors import LidarConfig

SMALL_LIDAR = LidarConfig(beams=271, line_rate_hz=20.0)


def _cfg(world: str, duration: float, **kw) -> SimConfig:
    kw.setdefault("lidar", SMALL_LIDAR)
    kw.setdefault("features", False)
    kw.setdefault("keyframe_interval_s", 2.0)
    return SimConfig(world=world, seed=kw.pop("seed", 3), duration_s=duration, **kw)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    return {
        "indoor": simulate(_cfg("indoor_obstacles", 16.0, camera=False, features=True), out),
        "outdoor": simulate(_cfg("outdoor_flexible", 8.0, camera_rate_hz=0.5), out),
        "patches": simulate(_cfg("terrain_patches", 6.0, camera=False), out),
        "wall": simulate(_cfg("climbing_wall", 14.0, keyframe_interval_s=4.0, image_width=320, image_height=240), out),
    }


def _support_interp(world):
    """Independent bilinear interpolation of the world's true support (scipy)."""
    g = world.grid
    X, Y = g.cell_centers()
    return RegularGridInterpolator((X[:, 0], Y[0, :]), world.support.astype(np.float64), bounds_error=False, fill_value=np.nan)


def _lidar_world(reader: SessionReader, pose: np.ndarray):
    """All stored scans transformed to the world with ``pose (N, 6)``: ``(P, 3)``, frame of each."""
    pts, frames = [], []
    for k in reader.lidar_frames:
        s = reader.lidar_scan(int(k))
        R = rpy_to_matrix(*pose[k, 3:6])
        pts.append(s[:, :3].astype(np.float64) @ R.T + pose[k, :3])
        frames.append(np.full(len(s), k))
    return np.concatenate(pts), np.concatenate(frames)


@pytest.mark.parametrize("name", ["indoor", "outdoor", "patches", "wall"])
def test_true_pose_rests_on_true_support(runs, name):
    res = runs[name]
    interp = _support_interp(res.world)
    P = res.points_world  # (N, P, 3) robot points at the true, noise-free pose
    h = interp(P[..., :2].reshape(-1, 2)).reshape(P.shape[:2])
    gap = P[..., 2] - h
    worst = int(np.nanargmin(gap.min(1)))
    assert np.nanmin(gap) >= -0.01, (
        f"{name}: a robot point lies {-np.nanmin(gap):.3f} m below the true support at frame {worst} "
        f"(solver max_violation there {res.max_violation[worst]:.3f} m)")
    assert np.all(np.abs(gap[res.contact]) <= 0.01), f"{name}: a support point is off the support by {np.abs(gap[res.contact]).max():.3f} m"
    lowest = np.nanmin(gap, axis=1)
    assert np.all(lowest <= 0.01), f"{name}: the robot floats {lowest.max():.3f} m above the support at frame {int(np.argmax(lowest))}"
    # the recorded pose differs from the true one by the SLAM error only (centimetres)
    d = np.abs(res.recorded_pose[:, :3] - res.true_pose[:, :3])
    assert 0.0 < d.max() < 0.1


@pytest.mark.parametrize("name", ["indoor", "wall"])
def test_true_poses_are_stored_as_truth(runs, name):
    res = runs[name]
    r = SessionReader(res.path)
    np.testing.assert_array_equal(np.asarray(r.truth_poses), res.true_pose)  # noise-free, the solver's
    np.testing.assert_array_equal(np.asarray(r.poses), res.recorded_pose)  # SLAM-like estimate
    assert r.manifest["files"]["truth/frame_pose.npy"]["truth"] is True
    assert not np.array_equal(np.asarray(r.poses), np.asarray(r.truth_poses))


def test_lidar_on_grass_lies_above_support(runs):
    res = runs["outdoor"]
    r = SessionReader(res.path)
    pw, _ = _lidar_world(r, res.true_pose)
    g = res.world.grid
    i, j, inside = g.world_to_cell(pw[:, :2])
    mat = g.layers["material"][np.clip(i, 0, g.shape[0] - 1), np.clip(j, 0, g.shape[1] - 1)]
    above = pw[:, 2] - _support_interp(res.world)(pw[:, :2])
    grass = inside & (mat == material_id("grass"))
    assert grass.sum() > 1000
    a = above[grass]
    assert np.quantile(a, 0.01) > 0.05 and np.median(a) > 0.1, f"grass returns only {np.median(a):.3f} m above support"
    assert np.quantile(a, 0.99) < 0.55
    # rigid ground returns the support itself (noise only)
    rigid = inside & np.isin(mat, [material_id("dirt"), material_id("cobblestone"), material_id("gravel")])
    if rigid.sum() > 100:
        assert abs(np.median(above[rigid])) < 0.02


def test_absorbing_surfaces_return_little(runs):
    res = runs["outdoor"]
    mats = res.lidar_world  # true world positions of the returns
    g = res.world.grid
    i, j, inside = g.world_to_cell(mats[:, :2])
    m = g.layers["material"][np.clip(i, 0, g.shape[0] - 1), np.clip(j, 0, g.shape[1] - 1)]
    dens_water = (m == material_id("shallow_water")).sum() / max((g.layers["material"] == material_id("shallow_water")).sum(), 1)
    dens_grass = (m == material_id("grass")).sum() / (g.layers["material"] == material_id("grass")).sum()
    assert MATERIALS[material_id("shallow_water")].dropout > 0.5
    assert dens_water < dens_grass


def _world_dem_crop(pw, robot_z, pose_k, ceiling, statistic, res=0.1, shape=(256, 256), n=400):
    """Independent reference of a keyframe map (docs/SIMULATOR.md "Keyframes"): a world-frame DEM
    (``build_dem``) of the points ``pw (P, 3)`` on cells aligned like the simulator's world grid
    (an unrotated crop is cell-aligned: centres at ``0.05 + i * 0.1`` for an even shape), cropped
    robot-centric at ``pose_k`` with ``Heightmap.crop_robot_centric`` (bilinear, NaN-aware), NaN
    where the nearest world cell has no point."""
    off = 0.5 * res if shape[0] % 2 == 0 else 0.0
    nc = np.round((pose_k[:2] - off) / res)
    center = off + (nc - 0.5) * res  # n cells centred on the nearest world cell
    dem = build_dem(pw, res, (n, n), tuple(center), "map", ceiling=ceiling, robot_z=robot_z, statistic=statistic)
    crop = dem.crop_robot_centric(pose_k[0], pose_k[1], pose_k[2], pose_k[5], shape, res, layers=["elevation", "count"])
    return np.where(crop.layers["count"] > 0, crop.elevation, np.nan)


def _differ(a, b):
    return (np.isnan(a) != np.isnan(b)) | (np.abs(np.nan_to_num(a - b)) > 1e-3)


@pytest.mark.parametrize("name", ["indoor", "outdoor"])
def test_sparse_input_holds_no_measurement_after_t(runs, name):
    """The sparse input of keyframe k equals the world DEM of the stored scans of frames <= k only
    (cropped at k), the ground truth that of all scans; the scans after k would have changed it."""
    res = runs[name]
    r = SessionReader(res.path)
    pose = r.poses
    pw, fr = _lidar_world(r, pose)  # registered with the recorded poses, as the simulator does
    stat = r.manifest["simulator"]["statistic"]
    ceiling = res.world.ceiling_m
    rz = pose[fr, 2]  # the robot height of each return's own scan (ceiling reference)
    checked_future = False
    kfs = [int(k) for k in r.keyframe_indices]
    for kf, k in enumerate(kfs):
        past = fr <= k
        got = r.input_heightmap(kf).elevation
        want = _world_dem_crop(pw[past], rz[past], pose[k], ceiling, stat)
        differ = _differ(got, want)
        assert differ.mean() < 5e-4, f"keyframe {kf}: sparse input differs from the scans up to t in {differ.sum()} cells"
        allm = _world_dem_crop(pw, rz, pose[k], ceiling, stat)
        gt = r.ground_truth_heightmap(kf).elevation
        assert _differ(gt, allm).mean() < 5e-4, f"keyframe {kf}: ground truth differs from the DEM of all scans"
        if kf + 1 < len(kfs):
            # the scans up to the next keyframe would have changed this keyframe's input
            nxt = _world_dem_crop(pw[fr <= kfs[kf + 1]], rz[fr <= kfs[kf + 1]], pose[k], ceiling, stat)
            if _differ(got, nxt).mean() > 1e-2 and _differ(got, allm).mean() > 1e-2:
                checked_future = True
    assert checked_future, "no keyframe where later scans would have changed the sparse input"


def test_features_are_cell_means_of_past_returns(runs):
    """Feature channel 0 (lidar intensity) of keyframe k: the mean intensity per world cell of the
    returns of frames <= k (ceiling removed), cropped like the heights; NaN where the sparse input is;
    the last channel (lidar_height_spread) the per-cell max minus mean of those returns' heights."""
    res = runs["indoor"]
    r = SessionReader(res.path)
    pose = r.poses
    assert r.manifest["keyframes"]["feature_names"][0] == "lidar_intensity"
    pts, frames = [], []
    for k in r.lidar_frames:
        s = r.lidar_scan(int(k))
        R = rpy_to_matrix(*pose[k, 3:6])
        pts.append(np.concatenate([s[:, :3].astype(np.float64) @ R.T + pose[k, :3], s[:, 3:4]], 1))
        frames.append(np.full(len(s), k))
    pts, fr = np.concatenate(pts), np.concatenate(frames)
    keep = pts[:, 2] <= pose[fr, 2] + res.world.ceiling_m
    pts, fr = pts[keep], fr[keep]
    for kf, k in enumerate(r.keyframe_indices):
        k = int(k)
        past = fr <= k
        pv = pts[past][:, [0, 1, 3]]  # x, y, intensity: the DEM's "mean" is the mean intensity
        want = _world_dem_crop(pv, None, np.r_[pose[k, :2], 0.0, 0.0, 0.0, pose[k, 5]], None, "mean")
        sparse = r.input_heightmap(kf)
        got = sparse.layers["lidar_intensity"]
        want[np.isnan(sparse.elevation)] = np.nan
        assert np.array_equal(np.isnan(got), np.isnan(want)) or (np.isnan(got) != np.isnan(want)).mean() < 5e-4
        both = np.isfinite(got) & np.isfinite(want)
        assert both.sum() > 1000
        assert np.quantile(np.abs(got[both] - want[both]), 0.999) < 1e-3, f"keyframe {kf}: intensity means differ"
        colours = np.stack([sparse.layers[c] for c in ("red", "green", "blue")])
        fin = np.isfinite(colours)
        assert np.array_equal(fin.all(0), np.isfinite(sparse.elevation)) and colours[fin].min() >= 0 and colours[fin].max() <= 1
        # lidar_height_spread: max minus mean of the past return heights per world cell (build_dem
        # as the independent reference; the crop is linear, so crop(max) - crop(mean))
        pz, at = pts[past][:, :3], np.r_[pose[k, :2], 0.0, 0.0, 0.0, pose[k, 5]]
        want = _world_dem_crop(pz, None, at, None, "max") - _world_dem_crop(pz, None, at, None, "mean")
        want[np.isnan(sparse.elevation)] = np.nan
        got = sparse.layers["lidar_height_spread"]
        both = np.isfinite(got) & np.isfinite(want)
        assert both.sum() > 1000 and (np.isnan(got) != np.isnan(want)).mean() < 5e-4
        assert np.quantile(np.abs(got[both] - want[both]), 0.999) < 1e-3, f"keyframe {kf}: height spreads differ"
        assert got[both].min() >= -1e-4


@pytest.mark.parametrize("name", ["indoor", "outdoor", "patches", "wall"])
def test_ground_truth_covers_driven_cells(runs, name):
    res = runs[name]
    r = SessionReader(res.path)
    pose = r.poses
    true_xy = res.true_pose[:, :2]
    fracs = []
    for kf, k in enumerate(r.keyframe_indices):
        gt = r.ground_truth_heightmap(kf)
        c, s = np.cos(pose[k, 5]), np.sin(pose[k, 5])
        d = true_xy - pose[k, :2]
        rc = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
        i, j, inside = gt.world_to_cell(rc)
        cells = np.unique(np.stack([i[inside], j[inside]], -1), axis=0)
        fracs.append(np.isfinite(gt.elevation[cells[:, 0], cells[:, 1]]).mean())
    assert min(fracs) >= 0.9, f"{name}: ground truth covers only {min(fracs):.2%} of the driven cells"


def test_truth_crops_match_core_crop():
    from terrainstudio.sessions.simulate.run import truth_crops
    from terrainstudio.sessions.simulate.worlds import make_world

    w = make_world("outdoor_flexible", 1)
    poses = np.array([[3.3, -2.1, 0.2, 0.0, 0.0, 0.7], [20.0, 20.0, 0.0, 0.0, 0.0, -2.0]])
    sup, cls = truth_crops(w, poses)
    hm = w.support_heightmap()
    for n, p in enumerate(poses):
        ref = hm.crop_robot_centric(p[0], p[1], p[2], p[5])
        np.testing.assert_allclose(sup[n], ref.elevation, atol=1e-5, equal_nan=True)
        np.testing.assert_array_equal(cls[n], ref.layers["material"])


def _digest(path: Path) -> dict[str, str]:
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(path.rglob("*")) if p.is_file()}


def test_same_seed_gives_identical_files(tmp_path):
    cfg = dict(world="climbing_wall", duration_s=2.0, lidar=SMALL_LIDAR, keyframe_interval_s=1.0, image_width=160, image_height=120)
    a = simulate(SimConfig(seed=7, **cfg), tmp_path / "a").path
    b = simulate(SimConfig(seed=7, **cfg), tmp_path / "b").path
    c = simulate(SimConfig(seed=8, **cfg), tmp_path / "c").path
    da, db, dc = _digest(a), _digest(b), _digest(c)
    assert da == db
    assert da["frames/pose.npy"] != dc["frames/pose.npy"]
    assert validate_session(a) == [] or all(p.severity != "error" for p in validate_session(a))


def test_flipper_mode_changes_before_obstacles(runs):
    res = runs["indoor"]
    r = SessionReader(res.path)
    names = r.manifest["channels"]["flipper_mode_names"]
    mode = np.asarray(r.flipper_mode)
    pitch = res.true_pose[:, 4]
    climbing = np.flatnonzero(pitch < np.radians(-5))  # nose up: climbing the pallet
    assert len(climbing), "the run never climbs"
    k = int(climbing[0])
    assert names[mode[k]] in ("front_obstacle", "edge_traversing")
    start = k
    while start > 0 and mode[start - 1] == mode[k]:
        start -= 1
    x = res.true_pose[:, :2]
    travelled = np.linalg.norm(np.diff(x[start:k + 1], axis=0), axis=1).sum()
    assert travelled > 0.3, "the obstacle mode was chosen only when the robot was already climbing"
    # the robot stands still while the flippers move (doc 002 Fig. 6.2)
    j = np.asarray(r.joints)
    moving_flippers = np.abs(np.diff(j, axis=0)).max(1) > 1e-6
    speed = np.linalg.norm(np.diff(x, axis=0), axis=1) * 10
    inner = moving_flippers[1:-1] & moving_flippers[:-2] & moving_flippers[2:]  # not the first / last step
    assert inner.any() and np.all(speed[1:-1][inner] < 0.02)


def test_legged_stance_forces_and_footholds(runs):
    res = runs["patches"]
    r = SessionReader(res.path)
    f, c, p = np.asarray(r.foot_force), np.asarray(r.foot_contact), np.asarray(r.foot_positions)
    assert f.shape[1] == 4 and c.dtype == bool
    duty = c.mean()
    assert 0.5 < duty < 0.8
    mg = res.robot.total_mass * 9.81
    fz_sum = (f[..., 2] * c).sum(1)
    assert abs(np.median(fz_sum) / mg - 1.0) < 0.25
    assert np.all(np.abs(f[..., 2][~c]) < 10.0)  # swing feet carry no load (sensor noise only)
    # stance feet stand still on the support
    stay = c[1:] & c[:-1]
    moved = np.linalg.norm(p[1:, :, :2] - p[:-1, :, :2], axis=-1)[stay]
    assert np.all(moved < 1e-6)
    h = _support_interp(res.world)(p[..., :2].reshape(-1, 2)).reshape(c.shape)
    assert np.all(np.abs(p[..., 2] - h)[c] < 0.04)


def test_power_gives_material_cost_of_transport():
    rng = np.random.default_rng(0)
    t = np.arange(200) * 0.1
    pose = np.zeros((200, 6))
    pose[:, 0] = 0.5 * t
    mass = 30.0
    flat = {}
    for name in ("asphalt", "sand"):
        mats = np.full(200, material_id(name))
        flat[name] = P = power_signal(pose, t, mats, mass, rng, idle_w=0.0)
        cot = P / (mass * 9.81 * 0.5)  # doc 003 eq. 1
        assert abs(np.median(cot) - MATERIALS[material_id(name)].cot) < 0.03
    # uphill costs more than flat ground
    up = pose.copy()
    up[:, 2] = 0.1 * up[:, 0]
    P_up = power_signal(up, t, np.full(200, material_id("asphalt")), mass, rng, idle_w=0.0)
    assert np.median(P_up) > 1.1 * np.median(flat["asphalt"])


def test_climbing_wall_camera_tilts_holds_and_depth(runs):
    res = runs["wall"]
    r = SessionReader(res.path)
    cam = r.cameras[0]
    info = r.camera(cam)
    tilt = np.degrees(r.camera_tilt(cam))
    assert tilt.min() < -30 and tilt.max() > 30 and np.all(np.abs(tilt) <= 46)
    seen = set()
    wall_x = []
    for m in range(len(r.camera_frames(cam))):
        holds = r.truth_holds(cam, m)
        seen |= set(np.unique(holds).tolist())
        depth = r.depth(cam, m)
        cls = r.truth_image_class(cam, m)
        k = int(r.camera_frames(cam)[m])
        T = r.camera_pose(cam, m)  # per-image extrinsics of the moving arm camera
        vv, uu = np.nonzero((cls == material_id("wall")) & np.isfinite(depth) & (depth < 3.5))
        if len(uu) == 0:
            continue
        z = depth[vv, uu].astype(np.float64)
        K = info.K
        pc = np.stack([(uu - K[0, 2]) / K[0, 0] * z, (vv - K[1, 2]) / K[1, 1] * z, z], -1)
        pose = res.true_pose[k]
        pb = pc @ T[:3, :3].T + T[:3, 3]
        pw = pb @ rpy_to_matrix(*pose[3:6]).T + pose[:3]
        front = (np.abs(pw[:, 1]) < 2.9) & (pw[:, 2] > 0.1) & (pw[:, 2] < 2.9)  # the wall's front face
        wall_x.append(pw[front, 0])
    assert {1, 2, 3} <= seen, f"hold classes seen: {seen}"
    wx = np.concatenate(wall_x)
    # depth is z-depth: back-projected wall pixels lie on the wall plane x = 4 m
    assert len(wx) > 1000 and abs(np.median(wx) - 4.0) < 0.01 and np.quantile(np.abs(wx - 4.0), 0.95) < 0.05


def test_unknown_world_is_refused(tmp_path):
    with pytest.raises(ValueError, match="world"):
        simulate(SimConfig(world="moon"), tmp_path)
