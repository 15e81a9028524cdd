"""solve_pose(polish=True) reaches true local minima of eq. 5 (checked with scipy's SLSQP on the
exact objective and bilinear heights, terrainstudio.testing.physics_reference); tip-over flag."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter

from terrainstudio.core import Heightmap
from terrainstudio.physics import solve_pose
from terrainstudio.physics.polish import polish_poses, true_constraints, true_kkt, _Terrain
from terrainstudio.physics.pose import _solution, tipped_over
from terrainstudio.robots import load_robot
from terrainstudio.testing.physics_reference import slsqp_rest

pytestmark = pytest.mark.usefixtures("physics_backend")


@pytest.fixture(scope="module")
def rough_case():
    rng = np.random.default_rng(0)
    z = gaussian_filter(rng.normal(0, 1, (80, 80)), 2.5)
    h = (z / z.std() * 0.12).astype(np.float32)  # steep and rough: 12 cm sigma, 25 cm correlation
    h[30:34, 40:46] = np.nan
    B = 16
    x, y, yaw = rng.uniform(-2.0, 2.0, B), rng.uniform(-2.0, 2.0, B), rng.uniform(-np.pi, np.pi, B)
    return h, x, y, yaw


def _com(sol, robot):
    w = robot.masses / robot.masses.sum()
    return (sol.points_world[..., 2] * w).sum(1)


def test_polished_poses_are_local_minima_that_slsqp_does_not_improve(rough_case):
    h, x, y, yaw = rough_case
    robot = load_robot("tracked_flippers")
    plain = solve_pose(h[None], x, y, yaw, robot)
    sol = solve_pose(h[None], x, y, yaw, robot, polish=True)
    assert sol.polished and not plain.polished
    assert np.all(sol.max_violation <= 1e-3) and not sol.tipped.any()
    assert sol.converged.mean() >= 0.9
    com, com_plain = _com(sol, robot), _com(plain, robot)
    # the polish only descends, up to the plain solve's own penetration (its penalty lets points sink
    # ~1 / (rho n) into the terrain; the polish ends with rho = 1e6 and lifts out of it)
    assert np.all(com <= com_plain + np.maximum(plain.max_violation, 0.0) + 1e-5)
    moved, lowered = [], []
    for k in range(len(x)):
        q, e, _ = slsqp_rest(h, 0.1, (0.0, 0.0), robot.points, robot.masses, x[k], y[k], yaw[k], [sol.z[k], sol.roll[k], sol.pitch[k]])
        moved.append(math.degrees(max(abs(q[1] - sol.roll[k]), abs(q[2] - sol.pitch[k]))))
        lowered.append(com[k] - e)
    moved, lowered = np.array(moved), np.array(lowered)
    assert np.median(moved) < 0.01 and moved.max() < 1.0, moved
    assert lowered.max() < 1e-4, lowered  # SLSQP finds no lower centre of mass nearby (0.1 mm)


def test_polish_keeps_the_analytic_pose_on_a_plane():
    robot = load_robot("kkt_reference")
    hm = Heightmap.from_function(lambda X, Y: 0.3 * X + 0.1 * Y, (64, 64), 0.1)
    sol = solve_pose(hm, [0.0, 0.4], [0.0, -0.2], [0.0, 0.7], robot, polish=True)
    # facing +x on h = s x: pitch -atan(0.3) in the yaw-0 case; both poses rest on the plane
    assert abs(sol.pitch[0] + math.atan(0.3)) < 2e-3 and sol.converged.all()
    assert np.all(np.abs(sol.max_violation) < 1e-3) and np.all(sol.stationarity < 1e-4)


def test_true_constraint_gradient_equals_finite_differences(rough_case):
    h, x, y, yaw = rough_case
    robot = load_robot("kkt_reference")
    t = torch.as_tensor(h)[None]
    ter = _Terrain(t, 0.1, torch.zeros(1, 2, dtype=torch.float64), robot.points[None], x[:4], y[:4], yaw[:4])
    q = torch.tensor([[0.3, 0.1, -0.05], [0.2, -0.2, 0.1], [0.1, 0.0, 0.0], [0.25, 0.3, 0.2]], dtype=torch.float64)
    c, G, _ = true_constraints(ter, q)
    eps = 1e-7
    for k in range(3):
        dq = torch.zeros_like(q)
        dq[:, k] = eps
        cp, _, _ = true_constraints(ter, q + dq, grad=False)
        cm, _, _ = true_constraints(ter, q - dq, grad=False)
        fd = (cp - cm) / (2 * eps)
        ok = torch.isfinite(c) & torch.isfinite(fd) & (fd - G[..., k]).abs().lt(1e-3)  # kinks (cell edges) aside
        assert ok.float().mean() > 0.95


def test_tipped_over_is_flagged_and_not_converged():
    assert tipped_over([0.0, 2.0, 0.0, -1.7, 3.0], [0.0, 0.0, 1.8, 0.0, 3.0]).tolist() == [False, True, True, True, False]
    # a robot resting on its back on flat ground is a genuine equilibrium: the flag keeps it out of "converged"
    robot = load_robot("kkt_reference")
    t = torch.zeros(1, 40, 40, dtype=torch.float64)
    cen = torch.zeros(1, 2, dtype=torch.float64)
    x, y, yaw = np.zeros(2), np.zeros(2), np.zeros(2)
    z, roll, pitch, _ = polish_poses(t, 0.1, cen, robot.points[None], robot.masses, x, y, yaw, np.array([0.2, 0.2]), np.array([math.pi, 0.0]), np.zeros(2), 1e-3)
    viol, contact, heights, pts, lam, stat = true_kkt(t, 0.1, cen, robot.points[None], robot.masses, x, y, yaw, z, roll, pitch, 1e-3)
    sol = _solution(x, y, yaw, z, roll, pitch, pts, heights, contact, viol, lam, stat, 1, 1e-3, True)
    assert np.all(stat < 1e-4) and np.all(viol <= 1e-3)  # both balance
    assert sol.tipped.tolist() == [True, False] and sol.converged.tolist() == [False, True]


def test_projected_descent_keeps_touching_points_out_and_descends():
    """At a vertex (more touching points than unknowns) the fallback direction is the negative NNLS
    residual: tangent to the points that carry force, away from the others, downhill for the weight."""
    from terrainstudio.physics.polish import _projected_descent

    rng = np.random.default_rng(3)
    B, N = 32, 6
    G = torch.as_tensor(rng.normal(0, 0.3, (B, N, 3)))
    G[..., 0] = -1.0  # d c_i / d z = -1: raising the robot lifts every point
    b = torch.as_tensor(np.column_stack([np.ones(B), rng.normal(0, 0.2, (B, 2))]))
    act = torch.ones(B, N, dtype=torch.float64)
    d, slope = _projected_descent(b, b, G, act)
    moving = d.abs().amax(1) > 0
    assert moving.any() and (~moving).any()  # some random vertices are already balanced
    assert torch.all((G @ d[..., None])[..., 0] <= 1e-9)  # no touching point is pushed into the terrain
    assert torch.all(slope[moving] < 0) and torch.all(slope[~moving] == 0)
