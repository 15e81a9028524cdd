"""Pose solver (doc 000 eq. 1, 5): analytic cases, invariances, feasibility, bad input."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from terrainstudio.core import Heightmap, sample_bilinear
from terrainstudio.physics import solve_pose
from terrainstudio.physics._grid import PreparedGrid
from terrainstudio.robots import load_robot

DEG = math.pi / 180


# every test runs on both implementations: the compiled CPU kernels and the torch code
pytestmark = pytest.mark.usefixtures("physics_backend")


@pytest.fixture(scope="module")
def tracked():
    return load_robot("tracked_flippers")


def _smooth_rough(shape, sigma_m, cells=3, seed=0):
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    z = gaussian_filter(rng.normal(0, 1, shape), cells)
    return (z / z.std() * sigma_m).astype(np.float32)


@pytest.mark.parametrize("with_nan", [False, True])
@pytest.mark.parametrize("maps", [1, 3])
def test_prepared_grid_matches_core_sample_bilinear(with_nan, maps, monkeypatch):
    rng = np.random.default_rng(1)
    g = rng.normal(0, 1, (maps, 20, 17)).astype(np.float32)
    if with_nan:
        g[rng.random(g.shape) < 0.3] = np.nan
    uv = torch.as_tensor(rng.uniform(-1.5, 19.5, (maps, 500, 2)), dtype=torch.float32)
    ref = sample_bilinear(torch.as_tensor(g), uv)
    for cap in (1 << 22, 1):  # packed coefficients, and the general (core) rule
        monkeypatch.setattr("terrainstudio.physics._grid._COEF_MAX_CELLS", cap)
        pg = PreparedGrid(torch.as_tensor(g), 0.1, torch.zeros(1, 2))
        assert pg.mode == ("general" if with_nan or cap == 1 else "coef")
        out = pg.sample_uv(uv[..., 0], uv[..., 1], pg.offsets(maps))
        np.testing.assert_array_equal(torch.isnan(out).numpy(), torch.isnan(ref).numpy())
        np.testing.assert_allclose(out.nan_to_num(0).numpy(), ref.nan_to_num(0).numpy(), atol=2e-5)


@pytest.mark.parametrize("slope", [0.1, 0.3, 0.6])
def test_plane_of_known_slope_gives_pitch_and_roll(tracked, slope):
    """h = s x: facing +x the pitch is -atan(s) (nose up); yawed 90 deg the roll is -atan(s)."""
    hm = Heightmap.from_function(lambda X, Y: slope * X + 0.2, (96, 96), 0.1)
    sol = solve_pose(hm, x=[0.0, 0.5, 0.0], y=[0.0, -0.3, 0.0], yaw=[0.0, 0.0, math.pi / 2], robot=tracked)
    assert sol.converged.all()
    expect = -math.atan(slope)
    assert abs(sol.pitch[0] - expect) < 0.5 * DEG and abs(sol.roll[0]) < 0.5 * DEG
    assert abs(sol.pitch[1] - expect) < 0.5 * DEG
    assert abs(sol.roll[2] - expect) < 0.5 * DEG and abs(sol.pitch[2]) < 0.5 * DEG
    assert np.all(sol.max_violation <= 1e-3)


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.0])
def test_plane_general_direction_matches_normal(tracked, yaw):
    gx, gy = 0.25, -0.15
    hm = Heightmap.from_function(lambda X, Y: gx * X + gy * Y, (96, 96), 0.1)
    sol = solve_pose(hm, [0.3], [0.1], [yaw], tracked)
    # body z axis must equal the plane normal
    from terrainstudio.core import rpy_to_matrix

    R = rpy_to_matrix(sol.roll[0], sol.pitch[0], yaw)
    n = np.array([-gx, -gy, 1.0]) / math.sqrt(1 + gx * gx + gy * gy)
    assert np.degrees(np.arccos(np.clip(R[:, 2] @ n, -1, 1))) < 0.5


@pytest.mark.parametrize("name", ["tracked_flippers", "kkt_reference", "quadruped", "hexapod"])
def test_flat_ground_rests_on_lowest_points(name):
    robot = load_robot(name)
    ground = 0.37
    heights = np.full((1, 64, 64), ground, np.float32)
    sol = solve_pose(heights, x=[0.0, 1.0], y=[0.0, -0.5], yaw=[0.0, 1.0], robot=robot)
    assert sol.converged.all()
    np.testing.assert_allclose(sol.roll, 0.0, atol=1e-4)
    np.testing.assert_allclose(sol.pitch, 0.0, atol=1e-4)
    np.testing.assert_allclose(sol.z, ground - robot.points[:, 2].min(), atol=2e-4)
    lowest = np.isclose(robot.points[:, 2], robot.points[:, 2].min(), atol=1e-9)
    assert sol.contact[:, lowest].all()
    # contact forces carry the weight
    np.testing.assert_allclose(sol.multipliers.sum(1), robot.total_mass * 9.81, rtol=2e-3)


def test_flipper_mode_changes_height(tracked):
    heights = np.zeros((1, 64, 64), np.float32)
    s1 = solve_pose(heights, [0.0], [0.0], [0.0], tracked, joint_angles="unstable_terrain")
    s5 = solve_pose(heights, [0.0], [0.0], [0.0], tracked, joint_angles="edge_traversing")
    lowest5 = tracked.points_at("edge_traversing")[:, 2].min()
    assert abs(s5.z[0] + lowest5) < 2e-4 and s5.z[0] > s1.z[0] + 0.1
    # per-pose joint angles (B, J)
    A = np.stack([tracked.mode_angles(1), tracked.mode_angles(5)])
    s = solve_pose(heights, [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], tracked, joint_angles=A)
    np.testing.assert_allclose(s.z, [s1.z[0], s5.z[0]], atol=1e-5)


def test_yaw_invariance_on_rotationally_symmetric_terrain(tracked):
    """Off-centre on a bowl: roll and pitch depend on the yaw relative to the radial direction only."""
    hm = Heightmap.from_function(lambda X, Y: 0.12 * (X * X + Y * Y), (300, 300), 0.02)
    R = 1.2
    phi = 0.4  # heading relative to the radial direction
    thetas = np.linspace(0, 2 * math.pi, 9)[:-1]
    sol = solve_pose(hm, R * np.cos(thetas), R * np.sin(thetas), thetas + phi, tracked)
    assert sol.converged.all()
    assert np.ptp(sol.roll) < 0.5 * DEG and np.ptp(sol.pitch) < 0.5 * DEG
    assert abs(sol.roll[0]) > 2 * DEG  # not trivially flat


@pytest.mark.parametrize("seed", [0, 4, 6])
def test_no_point_below_terrain_beyond_tolerance(tracked, seed):
    """Independent check with Heightmap.sample (core bilinear) at the returned world points."""
    hm = Heightmap({"elevation": _smooth_rough((128, 128), 0.08, seed=seed)}, 0.1, center=(3.0, -2.0))
    rng = np.random.default_rng(3 + seed)
    B = 200
    x = rng.uniform(-2, 8, B)
    y = rng.uniform(-7, 3, B)
    yaw = rng.uniform(-math.pi, math.pi, B)
    tol = 1e-3
    sol = solve_pose(hm, x, y, yaw, tracked, tol=tol)
    assert sol.converged.mean() > 0.95
    h = hm.sample(sol.points_world[..., :2])
    below = np.nanmax(h - sol.points_world[..., 2], axis=1)
    assert np.all(below[sol.converged] <= tol + 1e-5)
    assert np.all(sol.max_violation[sol.converged] <= tol)
    np.testing.assert_allclose(below, sol.max_violation, atol=2e-5)
    # every converged pose is supported: at least two contacts and the weight carried
    assert np.all(sol.contact[sol.converged].sum(1) >= 2)
    np.testing.assert_allclose(sol.multipliers[sol.converged].sum(1), tracked.total_mass * 9.81, rtol=1e-3)
    assert np.all(sol.multipliers >= 0)
    # the weight rests on the contacts
    lam = sol.multipliers[sol.converged]
    clearance = (sol.points_world[..., 2] - sol.heights)[sol.converged]
    off = np.where(np.nan_to_num(clearance, nan=1.0) > 5 * tol, lam, 0.0).sum(1)
    assert np.all(off <= 0.02 * tracked.total_mass * 9.81)
    assert np.all(sol.multipliers[~sol.contact] == 0)  # contact forces act on contact points only


def test_batched_equals_one_by_one_and_map_layouts(tracked):
    z = _smooth_rough((80, 80), 0.05, seed=5)
    rng = np.random.default_rng(4)
    x, y, yaw = rng.uniform(-2, 2, 6), rng.uniform(-2, 2, 6), rng.uniform(-3, 3, 6)
    batch = solve_pose(z[None], x, y, yaw, tracked)
    for b in range(6):
        one = solve_pose(z[None], x[b : b + 1], y[b : b + 1], yaw[b : b + 1], tracked)
        assert abs(one.pitch[0] - batch.pitch[b]) < 1e-4 and abs(one.z[0] - batch.z[b]) < 1e-4
    # one map per pose, shifted centres via a list of Heightmaps: same physics
    hms = [Heightmap({"elevation": z}, 0.1, center=(10.0 * b, 0.0)) for b in range(6)]
    per = solve_pose(hms, x + 10.0 * np.arange(6), y, yaw, tracked)
    np.testing.assert_allclose(per.pitch, batch.pitch, atol=1e-4)
    np.testing.assert_allclose(per.z, batch.z, atol=1e-4)
    stack = solve_pose(torch.as_tensor(np.stack([z] * 6)), x, y, yaw, tracked)
    np.testing.assert_allclose(stack.roll, batch.roll, atol=1e-5)


def test_unknown_cells_are_free_and_float64(tracked):
    z = np.zeros((64, 64), np.float32)
    z[:, :32] = np.nan  # y < 0 unknown
    sol = solve_pose(z[None], [0.0], [0.0], [0.0], tracked, dtype=torch.float64)
    assert np.isnan(sol.heights[0][tracked.points[:, 1] < -0.16]).all()
    assert not sol.contact[0][tracked.points[:, 1] < -0.16].any()


def test_bad_input_raises_value_errors(tracked):
    h = np.zeros((1, 32, 32), np.float32)
    with pytest.raises(ValueError, match=r"x: expected finite values, found \[nan\]"):
        solve_pose(h, [np.nan], [0.0], [0.0], tracked)
    with pytest.raises(ValueError, match=r"yaw: expected finite values, found \[inf\]"):
        solve_pose(h, [0.0], [0.0], [np.inf], tracked)
    with pytest.raises(ValueError, match=r"y: expected shape \(2,\) like x, found \(3,\)"):
        solve_pose(h, [0.0, 1.0], [0.0, 1.0, 2.0], [0.0, 0.0], tracked)
    with pytest.raises(ValueError, match=r"heights: expected shape \(B, H, W\).*found \(1, 1, 2, 2\)"):
        solve_pose(np.zeros((1, 1, 2, 2)), [0.0], [0.0], [0.0], tracked)
    with pytest.raises(ValueError, match=r"heights: expected a batch of 1 or 2 maps.*found 3"):
        solve_pose(np.zeros((3, 8, 8)), [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], tracked)
    with pytest.raises(ValueError, match="heights: expected at least one known cell under the robot, found none"):
        solve_pose(np.full((1, 32, 32), np.nan), [0.0], [0.0], [0.0], tracked)
    with pytest.raises(ValueError, match="heights: expected at least one known cell.*poses \\[1\\]"):
        solve_pose(h, [0.0, 50.0], [0.0, 0.0], [0.0, 0.0], tracked)  # second pose off the map
    empty = copy.copy(tracked)
    empty.points = np.zeros((0, 3))
    with pytest.raises(ValueError, match=r"robot: expected a non-empty \(N, 3\) point set, found points of shape \(0, 3\)"):
        solve_pose(h, [0.0], [0.0], [0.0], empty)
    with pytest.raises(ValueError, match="robot: expected a RobotModel"):
        solve_pose(h, [0.0], [0.0], [0.0], "tracked_flippers")
    with pytest.raises(ValueError, match="tol: expected a positive"):
        solve_pose(h, [0.0], [0.0], [0.0], tracked, tol=0)


def test_collision_query_matches_solution(tracked):
    from terrainstudio.physics import collision_query

    hm = Heightmap({"elevation": _smooth_rough((96, 96), 0.05, seed=8)}, 0.1, center=(1.0, 1.0))
    rng = np.random.default_rng(6)
    x, y, yaw = rng.uniform(-1, 3, 5), rng.uniform(-1, 3, 5), rng.uniform(-3, 3, 5)
    sol = solve_pose(hm, x, y, yaw, tracked)
    clr = collision_query(hm, sol.poses(), tracked)
    assert isinstance(clr, np.ndarray) and clr.shape == (5, tracked.n_points)
    np.testing.assert_allclose(clr, sol.points_world[..., 2] - sol.heights, atol=1e-4)
    # tensor in, differentiable tensor out; lowering the robot by 1 cm lowers every clearance by 1 cm
    t = torch.as_tensor(hm.elevation, dtype=torch.float64)[None].requires_grad_(True)
    poses = torch.as_tensor(sol.poses())
    ct = collision_query(t, poses, tracked, resolution=0.1, center=(1.0, 1.0))
    ct.nansum().backward()
    assert t.grad is not None and t.grad.abs().sum() > 0
    lowered = poses.clone()
    lowered[:, 2] -= 0.01
    np.testing.assert_allclose(collision_query(hm, lowered, tracked), clr - 0.01, atol=1e-6)
    with pytest.raises(ValueError, match=r"poses: expected shape \(B, 6\)"):
        collision_query(hm, np.zeros((2, 3)), tracked)


def test_working_pool_size_does_not_change_results(tracked):
    """The pool refills converged slots from the queue; every pose's iterations are its own."""
    z = _smooth_rough((96, 96), 0.06, seed=11)
    rng = np.random.default_rng(12)
    B = 37
    x, y, yaw = rng.uniform(-3, 3, B), rng.uniform(-3, 3, B), rng.uniform(-3, 3, B)
    ref = solve_pose(z[None], x, y, yaw, tracked, chunk=512)
    for chunk in (1, 5, 16):
        s = solve_pose(z[None], x, y, yaw, tracked, chunk=chunk)
        np.testing.assert_array_equal(s.converged, ref.converged)
        np.testing.assert_allclose(s.roll, ref.roll, atol=1e-5)
        np.testing.assert_allclose(s.pitch, ref.pitch, atol=1e-5)
        np.testing.assert_allclose(s.z, ref.z, atol=1e-5)
        assert s.iterations == ref.iterations
    with pytest.raises(ValueError, match="chunk: expected >= 1, found 0"):
        solve_pose(z[None], x, y, yaw, tracked, chunk=0)


def test_per_pose_joint_angles_and_maps_in_small_pools(tracked):
    """Per-pose points (joint angles) and per-pose maps are gathered for the working rows only."""
    z = _smooth_rough((64, 64), 0.04, seed=13)
    B = 7
    rng = np.random.default_rng(14)
    maps = np.stack([z + 0.1 * b for b in range(B)]).astype(np.float32)
    modes = np.stack([tracked.mode_angles(1 + b % 5) for b in range(B)])
    x, y, yaw = rng.uniform(-1, 1, B), rng.uniform(-1, 1, B), rng.uniform(-3, 3, B)
    s = solve_pose(maps, x, y, yaw, tracked, joint_angles=modes, chunk=3)
    for b in range(B):
        one = solve_pose(maps[b : b + 1], x[b : b + 1], y[b : b + 1], yaw[b : b + 1], tracked, joint_angles=modes[b])
        assert abs(one.z[0] - s.z[b]) < 1e-4 and abs(one.roll[0] - s.roll[b]) < 1e-4 and abs(one.pitch[0] - s.pitch[b]) < 1e-4
    assert s.converged.all()
    assert np.all(s.max_violation <= 1e-3)


def test_converged_flag_is_consistent_with_the_returned_pose(tracked):
    hm = Heightmap({"elevation": _smooth_rough((128, 128), 0.1, seed=21)}, 0.1)
    rng = np.random.default_rng(22)
    B = 120
    sol = solve_pose(hm, rng.uniform(-4, 4, B), rng.uniform(-4, 4, B), rng.uniform(-3, 3, B), tracked, max_iters=12)
    # few iterations: some poses are not done; those that are satisfy the tolerance themselves
    assert 0.3 < sol.converged.mean() < 1.0
    assert np.all(sol.max_violation[sol.converged] <= 1e-3)
    assert sol.iterations <= 12


def test_stationarity_matches_scipy_and_defines_converged(tracked):
    """``stationarity`` is the force / torque balance residual with the contact forces; converged
    poses balance their weight (KKT of eq. 1 / 5) and are feasible."""
    from scipy.optimize import nnls

    from terrainstudio.physics.pose import KKT_TOL

    hm = Heightmap({"elevation": _smooth_rough((128, 128), 0.1, seed=23)}, 0.1)
    rng = np.random.default_rng(24)
    B = 60
    x, y, yaw = rng.uniform(-4, 4, B), rng.uniform(-4, 4, B), rng.uniform(-3, 3, B)
    for max_iters in (3, 50):
        # float64: the residual of an unfinished pose hangs on the 1 / d_i^2 weights of near-contact points
        sol = solve_pose(hm, x, y, yaw, tracked, max_iters=max_iters, dtype=torch.float64)
        np.testing.assert_array_equal(sol.converged, (sol.max_violation <= 1e-3) & (sol.stationarity <= KKT_TOL))
        mg = tracked.masses * 9.81
        for k in range(0, B, 6):  # the residual of the contact subsystem, by scipy, from the returned points
            X = sol.points_world[k]
            d = X[:, :2] - [sol.x[k], sol.y[k]]
            c, s = np.cos(sol.yaw[k]), np.sin(sol.yaw[k])
            xp, yp = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
            A = np.stack([np.ones_like(xp), np.cos(sol.pitch[k]) * yp, -xp])  # d z_i / d(z, roll, pitch)
            b = A @ mg
            ct = sol.contact[k]
            gap = (sol.heights[k] - X[:, 2])[ct]
            M = np.vstack([A[:, ct], np.diag(np.abs(gap).clip(1e-6))])
            lam, _ = nnls(M, np.concatenate([b, np.zeros(ct.sum())]), maxiter=2000)
            ref = np.linalg.norm(b - A[:, ct] @ lam) / np.linalg.norm(b)
            assert abs(sol.stationarity[k] - ref) <= 1e-6 + 1e-3 * ref
    assert sol.converged.mean() > 0.9 and np.all(sol.stationarity[sol.converged] <= KKT_TOL)
    early = solve_pose(hm, x, y, yaw, tracked, max_iters=1)
    assert early.stationarity.max() > 100 * KKT_TOL and early.converged.sum() < sol.converged.sum()
