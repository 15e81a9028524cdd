"""KKT-loss (doc 000 eq. 3, 4, Alg. 1): inner NNLS against scipy, consistency, gradients, bad input."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from scipy.optimize import nnls

from terrainstudio.core import Heightmap
from terrainstudio.physics import kkt_loss, nnls_dual, solve_pose
from terrainstudio.physics.kkt import D_FLOOR, kkt_system
from terrainstudio.robots import load_robot


# every test runs on both implementations: the compiled CPU kernels and the torch code
pytestmark = pytest.mark.usefixtures("physics_backend")


@pytest.fixture(scope="module")
def robots():
    return {n: load_robot(n) for n in ("kkt_reference", "tracked_flippers")}


def _random_case(robot, B, rng, H=32):
    heights = torch.as_tensor(rng.normal(0.0, 0.05, (B, H, H)))
    poses = torch.zeros(B, 6, dtype=torch.float64)
    poses[:, 0] = torch.as_tensor(rng.uniform(-0.3, 0.3, B))
    poses[:, 1] = torch.as_tensor(rng.uniform(-0.3, 0.3, B))
    poses[:, 2] = torch.as_tensor(rng.uniform(-0.05, 0.2, B))
    poses[:, 3] = torch.as_tensor(rng.uniform(-0.25, 0.25, B))
    poses[:, 4] = torch.as_tensor(rng.uniform(-0.25, 0.25, B))
    poses[:, 5] = torch.as_tensor(rng.uniform(-np.pi, np.pi, B))
    return heights, poses


@pytest.mark.parametrize("name", ["kkt_reference", "tracked_flippers"])
def test_inner_nnls_matches_scipy_on_stacked_system(robots, name):
    """>= 200 random terrains and poses: objective within 1e-6 |b|^2, multipliers within 1e-4."""
    robot = robots[name]
    rng = np.random.default_rng(10 if name == "kkt_reference" else 11)
    B = 220
    heights, poses = _random_case(robot, B, rng)
    res = kkt_loss(heights, poses, robot)
    d = res.d.numpy()
    _, _, _, A, b = kkt_system(torch.as_tensor(robot.points)[None], torch.as_tensor(robot.masses), poses)
    A, b = A.numpy(), b.numpy()
    lam = res.multipliers.numpy()
    assert np.all(lam >= 0)
    checked_unique = 0
    for k in range(B):
        M = np.vstack([A[k], np.diag(d[k])])
        rhs = np.concatenate([b[k], np.zeros(robot.n_points)])
        lam_ref, rnorm = nnls(M, rhs, maxiter=20 * robot.n_points)
        b2 = float(b[k] @ b[k])
        ours = float(np.sum((M @ lam[k] - rhs) ** 2))
        assert abs(ours - rnorm**2) <= 1e-6 * b2, (k, ours, rnorm**2)
        # the loss's stationarity + complementarity terms are that same objective
        assert abs(res.stationarity[k].item() + res.complementarity[k].item() - ours) <= 1e-9 * b2
        if np.abs(d[k]).min() > 10 * D_FLOOR:  # unique minimiser (strictly convex)
            scale = max(1.0, np.abs(lam_ref).max())
            np.testing.assert_allclose(lam[k], lam_ref, atol=1e-4 * scale, rtol=1e-4)
            checked_unique += 1
    assert checked_unique >= 200


def test_nnls_dual_degenerate_points_on_terrain():
    """Points exactly on the terrain (d = 0): any minimiser is right; objective still optimal."""
    robot = load_robot("kkt_reference")
    P = torch.as_tensor(robot.points)
    A = torch.stack([torch.ones(63), P[:, 1], -P[:, 0]])[None].double()
    b = (A * torch.as_tensor(robot.masses) * 9.81).sum(2)
    d = torch.where(P[:, 2] < -0.05, 0.0, -0.1).double()[None]
    lam, y, _ = nnls_dual(A, b, (d * d).clamp_min(D_FLOOR**2))
    obj = ((b - torch.einsum("bkn,bn->bk", A, lam)) ** 2).sum() + ((lam * d) ** 2).sum()
    assert obj.item() <= 1e-6 * (b * b).sum().item()
    np.testing.assert_allclose(lam.sum().item(), robot.total_mass * 9.81, rtol=1e-9)
    # removed points (D = inf) get no force
    D = torch.full((1, 63), float("inf"), dtype=torch.float64)
    D[0, :9] = 1.0
    lam2, _, _ = nnls_dual(A, b, D)
    assert torch.all(lam2[0, 9:] == 0)


@pytest.mark.parametrize("name", ["kkt_reference", "tracked_flippers"])
def test_loss_zero_on_consistent_map_and_positive_when_shifted(robots, name):
    robot = robots[name]
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(3)
    z = gaussian_filter(rng.normal(0, 1, (96, 96)), 3)
    z = (z / z.std() * 0.06).astype(np.float64)
    hm = Heightmap({"elevation": z.astype(np.float32)}, 0.1)
    B = 24
    x, y, yaw = rng.uniform(-2, 2, B), rng.uniform(-2, 2, B), rng.uniform(-np.pi, np.pi, B)
    sol = solve_pose(hm, x, y, yaw, robot, tol=1e-4, dtype=torch.float64)
    ok = sol.converged
    assert ok.mean() > 0.9
    poses = torch.as_tensor(sol.poses()[ok])
    heights = torch.as_tensor(hm.elevation.astype(np.float64))[None].expand(len(poses), -1, -1)
    res = kkt_loss(heights, poses, robot)
    assert torch.all(res.loss <= 1e-6 * res.b_norm2), (res.loss / res.b_norm2).max()
    up = kkt_loss(heights + 0.05, poses, robot)  # terrain raised 5 cm: collision
    down = kkt_loss(heights - 0.05, poses, robot)  # lowered 5 cm: the robot floats
    assert torch.all(up.loss >= 1e-5 * up.b_norm2) and torch.all(up.loss >= 100 * res.loss)
    assert torch.all(up.feasibility > 0)
    assert torch.all(down.loss >= 1e-5 * down.b_norm2) and torch.all(down.loss >= 100 * res.loss)
    assert torch.all(down.feasibility == 0)
    assert torch.all(down.stationarity > 100 * res.stationarity + 1e-9)


def test_gradcheck_float64_heights_and_poses():
    robot = load_robot("kkt_reference")
    rng = np.random.default_rng(7)
    heights = torch.as_tensor(rng.normal(0, 0.04, (2, 14, 12)), dtype=torch.float64).requires_grad_(True)
    poses = torch.tensor([[0.03, -0.02, 0.08, 0.05, -0.04, 0.3], [-0.02, 0.04, 0.12, -0.1, 0.08, -1.2]], dtype=torch.float64)
    poses.requires_grad_(True)

    def f(h, p):
        return kkt_loss(h, p, robot).loss

    assert torch.autograd.gradcheck(f, (heights, poses), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_stationarity_has_no_gradient_wrt_heights():
    robot = load_robot("kkt_reference")
    rng = np.random.default_rng(8)
    h = torch.as_tensor(rng.normal(0, 0.04, (3, 16, 16))).requires_grad_(True)
    poses = torch.zeros(3, 6, dtype=torch.float64)
    poses[:, 2] = 0.1
    res = kkt_loss(h, poses, robot)
    assert not res.stationarity.requires_grad  # no path from the heights (lambda* detached)
    assert res.complementarity.requires_grad and res.feasibility.requires_grad
    # with pose gradients on, stationarity depends on the pose
    res_p = kkt_loss(h, poses.clone().requires_grad_(True), robot)
    assert res_p.stationarity.requires_grad
    gc = torch.autograd.grad(res.complementarity.sum() + res.feasibility.sum(), h)[0]
    assert gc.abs().sum() > 0
    # gradients reach only cells under the robot
    assert (gc[:, :2].abs().sum() == 0) and (gc[:, -2:].abs().sum() == 0)


def test_gradient_descent_on_heights_lowers_the_loss():
    robot = load_robot("tracked_flippers")
    rng = np.random.default_rng(9)
    flat = np.zeros((4, 24, 24))
    poses = torch.zeros(4, 6, dtype=torch.float64)
    poses[:, 2] = -robot.points[:, 2].min()  # consistent with flat ground at 0
    poses[:, 5] = torch.as_tensor(rng.uniform(-np.pi, np.pi, 4))
    h = torch.as_tensor(flat + rng.normal(0, 0.03, flat.shape)).requires_grad_(True)
    opt = torch.optim.Adam([h], lr=2e-3)
    first = None
    for _ in range(150):
        loss = kkt_loss(h, poses, robot).loss.sum()
        if first is None:
            first = loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    final = kkt_loss(h.detach(), poses, robot).loss.sum().item()
    assert final < 0.2 * first


def test_float32_heights_and_shared_map(robots):
    robot = robots["tracked_flippers"]
    rng = np.random.default_rng(12)
    heights, poses = _random_case(robot, 8, rng)
    r64 = kkt_loss(heights, poses, robot)
    r32 = kkt_loss(heights.float().requires_grad_(True), poses.float(), robot)
    assert r32.loss.dtype == torch.float32
    np.testing.assert_allclose(r32.loss.detach().numpy(), r64.loss.numpy(), rtol=1e-3, atol=1e-3)
    r32.loss.sum().backward()
    shared = kkt_loss(heights[:1], poses, robot)  # one map for all poses
    each = kkt_loss(heights[:1].expand(8, -1, -1), poses, robot)
    np.testing.assert_allclose(shared.loss.numpy(), each.loss.numpy(), rtol=1e-12)


def test_unknown_cells_carry_no_force():
    robot = load_robot("kkt_reference")
    h = torch.zeros(1, 32, 32, dtype=torch.float64)
    h[0, :, :16] = float("nan")  # y < 0 unknown
    poses = torch.tensor([[0.0, 0.0, 0.1, 0.0, 0.0, 0.0]], dtype=torch.float64)
    res = kkt_loss(h, poses, robot)
    right = torch.as_tensor(robot.points[:, 1] < -0.05)
    assert torch.all(res.multipliers[0, right] == 0)
    assert torch.isnan(res.d[0, right]).all()
    assert torch.isfinite(res.loss).all()


def test_bad_input_raises_value_errors(robots):
    robot = robots["kkt_reference"]
    h = torch.zeros(2, 16, 16)
    good = torch.zeros(2, 6)
    bad = good.clone()
    bad[1, 3] = float("nan")
    with pytest.raises(ValueError, match=r"poses: expected finite values, found NaN or inf in rows \[1\]"):
        kkt_loss(h, bad, robot)
    bad[1, 3] = float("inf")
    with pytest.raises(ValueError, match="poses: expected finite"):
        kkt_loss(h, bad, robot)
    with pytest.raises(ValueError, match=r"poses: expected shape \(B, 6\).*found \(2, 5\)"):
        kkt_loss(h, torch.zeros(2, 5), robot)
    with pytest.raises(ValueError, match=r"heights: expected a floating \(B, H, W\) tensor.*found \(16, 16\)"):
        kkt_loss(torch.zeros(16, 16), good, robot)
    with pytest.raises(ValueError, match=r"heights: expected a batch of 1 or 2 maps.*found 3"):
        kkt_loss(torch.zeros(3, 16, 16), good, robot)
    empty = copy.copy(robot)
    empty.points = np.zeros((0, 3))
    with pytest.raises(ValueError, match=r"robot: expected a non-empty \(N, 3\) point set, found points of shape \(0, 3\)"):
        kkt_loss(h, good, empty)
    with pytest.raises(ValueError, match="heights: expected at least one known cell under the robot, found none.*samples \\[0, 1\\]"):
        kkt_loss(torch.full((2, 16, 16), float("nan")), good, robot)
    far = good.clone()
    far[1, 0] = 100.0
    with pytest.raises(ValueError, match="heights: expected at least one known cell.*samples \\[1\\]"):
        kkt_loss(h, far, robot)
    with pytest.raises(ValueError, match="C: expected a positive number, found 0"):
        kkt_loss(h, good, robot, C=0)


# ---------------------------------------------------------------- poses without gradient vs with
def _grad_both_paths(h, poses, robot, **kw):
    """Heights gradient for poses without gradient (the backend under test: compiled kernels with their
    scatter backward, or the torch reference) and for poses that require grad (always the torch reference)."""
    hf = h.clone().requires_grad_(True)
    rf = kkt_loss(hf, poses, robot, **kw)
    rf.loss.sum().backward()
    ha = h.clone().requires_grad_(True)
    ra = kkt_loss(ha, poses.clone().requires_grad_(True), robot, **kw)  # pose grad -> autograd path
    ra.loss.sum().backward()
    return rf, hf.grad, ra, ha.grad


@pytest.mark.parametrize("case", ["interior", "border_and_nan", "shared_map"])
def test_heights_gradient_equals_the_pose_gradient_path(robots, case):
    robot = robots["tracked_flippers"]
    rng = np.random.default_rng(21)
    B, H = 6, 20
    h = torch.as_tensor(rng.normal(0.0, 0.04, (B, H, H)))
    poses = torch.zeros(B, 6, dtype=torch.float64)
    poses[:, 2] = torch.as_tensor(rng.uniform(0.05, 0.12, B))
    poses[:, 3:5] = torch.as_tensor(rng.uniform(-0.15, 0.15, (B, 2)))
    poses[:, 5] = torch.as_tensor(rng.uniform(-np.pi, np.pi, B))
    if case == "border_and_nan":
        poses[:, 0] = 0.75  # the robot reaches over the map's edge (x up to ~1.2 m on a 2 m map)
        h[:, 12:15, 8:11] = float("nan")
    if case == "shared_map":
        h = h[:1]
    rf, gf, ra, ga = _grad_both_paths(h, poses, robot)
    torch.testing.assert_close(rf.loss, ra.loss.detach(), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(rf.multipliers, ra.multipliers, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(gf, ga, rtol=1e-9, atol=1e-10)
    assert gf.abs().sum() > 0
    if case == "border_and_nan":
        assert torch.isnan(rf.d).any() and torch.all(gf[:, 12:15, 8:11].isfinite())


def test_gradcheck_heights_only():
    robot = load_robot("kkt_reference")
    rng = np.random.default_rng(17)
    heights = torch.as_tensor(rng.normal(0, 0.04, (2, 14, 12)), dtype=torch.float64).requires_grad_(True)
    poses = torch.tensor([[0.03, -0.02, 0.08, 0.05, -0.04, 0.3], [-0.02, 0.04, 0.12, -0.1, 0.08, -1.2]], dtype=torch.float64)

    def f(h):  # (complementarity alone is not a min-value: its lambda* dependence is not cancelled)
        r = kkt_loss(h, poses, robot)
        return r.feasibility, r.loss

    assert torch.autograd.gradcheck(f, (heights,), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_nnls_dual_fallback_matches_scipy_when_newton_phase_is_cut():
    """With no plain Newton steps at all, the globalised phase alone must give the exact optimum."""
    robot = load_robot("tracked_flippers")
    rng = np.random.default_rng(5)
    heights, poses = _random_case(robot, 30, rng)
    res = kkt_loss(heights, poses, robot)
    _, _, _, A, b = kkt_system(torch.as_tensor(robot.points)[None], torch.as_tensor(robot.masses), poses)
    D = (res.d.nan_to_num(0.0) ** 2).clamp_min(D_FLOOR**2)
    for k_newton in (0, 1, 2):
        lam, y, _ = nnls_dual(A, b, D, newton_iters=k_newton)
        for k in range(0, 30, 7):
            M = np.vstack([A[k].numpy(), np.diag(res.d[k].nan_to_num(0.0).numpy())])
            rhs = np.concatenate([b[k].numpy(), np.zeros(robot.n_points)])
            lam_ref, rnorm = nnls(M, rhs, maxiter=20 * robot.n_points)
            ours = float(np.sum((M @ lam[k].numpy() - rhs) ** 2))
            assert abs(ours - rnorm**2) <= 1e-6 * float(b[k] @ b[k])
        torch.testing.assert_close(y, b - torch.einsum("bkn,bn->bk", A, lam), rtol=1e-9, atol=1e-6)
