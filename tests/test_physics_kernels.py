"""Compiled CPU kernels (numba) against the torch implementation and independent references.

The pose solver and KKT tests in ``test_physics_pose.py`` / ``test_physics_kkt.py`` run on both
backends; here the two are compared with each other case by case, the kernels' look-up against
:func:`terrainstudio.core.sample_bilinear`, the sparse heights gradient against the dense one, and
the backend switch itself.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter

from terrainstudio.core import sample_bilinear
from terrainstudio.physics import _kernels, kkt_loss, solve_pose
from terrainstudio.robots import load_robot

pytestmark = pytest.mark.skipif(not _kernels.available(), reason="numba kernels not available")


@pytest.fixture(scope="module")
def tracked():
    return load_robot("tracked_flippers")


def _rough(shape, sigma, cells, seed):
    rng = np.random.default_rng(seed)
    z = gaussian_filter(rng.normal(0, 1, shape), cells)
    return (z / z.std() * sigma).astype(np.float32)


@pytest.mark.parametrize("with_nan", [False, True])
def test_kernel_lookup_matches_core_sample_bilinear(with_nan):
    """Both look-up layouts (packed coefficients, NaN-aware values) equal ``sample_bilinear``."""
    rng = np.random.default_rng(3)
    g = rng.normal(0, 1, (2, 20, 17)).astype(np.float32)
    if with_nan:
        g[rng.random(g.shape) < 0.3] = np.nan
    val, coef, allknown = _kernels.padded_grids(g)
    assert allknown == (not with_nan)
    uv = rng.uniform(-1.5, 19.5, (2, 400, 2))
    uv[:, :50] = np.round(uv[:, :50] * 2) / 2  # exactly on cell centres and edges
    ref = sample_bilinear(torch.as_tensor(g), torch.as_tensor(uv, dtype=torch.float32)).numpy()
    out = np.array([[_kernels._height(coef, val, allknown, m, u, v, 20, 17) for u, v in uv[m]] for m in range(2)])
    np.testing.assert_array_equal(np.isnan(out), np.isnan(ref))
    np.testing.assert_allclose(np.nan_to_num(out), np.nan_to_num(ref), atol=2e-5)
    if not with_nan:  # the NaN-aware path gives the same numbers on a fully known grid
        out2 = np.array([[_kernels._corners(val, m, u, v, 20, 17)[0] for u, v in uv[m]] for m in range(2)])
        np.testing.assert_allclose(np.nan_to_num(out2), np.nan_to_num(ref), atol=2e-5)


@pytest.mark.parametrize("case", ["rough", "holes_and_border", "per_pose_maps_and_joints"])
def test_solve_pose_kernels_agree_with_torch(tracked, case):
    rng = np.random.default_rng(11)
    B = 64
    kw = dict(resolution=0.1)
    x, y = rng.uniform(-2.0, 2.0, B), rng.uniform(-2.0, 2.0, B)
    yaw = rng.uniform(-np.pi, np.pi, B)
    joints = None
    heights = _rough((64, 64), 0.05, 3, 2)[None]
    if case == "holes_and_border":
        heights = heights.copy()
        heights[0, 20:30, 25:40] = np.nan
        x[:16] = rng.uniform(2.5, 2.9, 16)  # the robot reaches over the map's edge (at 3.2 m)
    if case == "per_pose_maps_and_joints":
        heights = np.stack([_rough((40, 40), 0.04, 2, s) for s in range(B)])
        x, y = rng.uniform(-0.5, 0.5, B), rng.uniform(-0.5, 0.5, B)
        joints = rng.uniform(-0.6, 0.6, (B, len(tracked.joint_names)))
    a = solve_pose(heights, x, y, yaw, tracked, joint_angles=joints, backend="kernels", **kw)
    b = solve_pose(heights, x, y, yaw, tracked, joint_angles=joints, backend="torch", dtype=torch.float64, **kw)
    both = a.converged & b.converged
    assert both.mean() > 0.9
    # the same fixed points: attitude and height agree far inside the solver's tolerance
    assert np.abs(a.roll - b.roll)[both].max() < 2e-4
    assert np.abs(a.pitch - b.pitch)[both].max() < 2e-4
    assert np.abs(a.z - b.z)[both].max() < 2e-4
    np.testing.assert_allclose(a.points_world[both], b.points_world[both], atol=5e-4)
    assert (a.contact[both] == b.contact[both]).mean() > 0.99
    np.testing.assert_allclose(a.multipliers.sum(1)[both], tracked.masses.sum() * 9.81, rtol=1e-6)
    assert np.all(a.max_violation[a.converged] <= 1e-3)
    np.testing.assert_array_equal(np.isnan(a.heights), np.isnan(b.heights))
    if case == "holes_and_border":
        assert np.isnan(a.heights[:16]).any(axis=1).sum() >= 4  # points over the edge: free


def _kkt_case(robot, B, H, seed, nan=False, border=False):
    rng = np.random.default_rng(seed)
    h = torch.as_tensor(rng.normal(0.0, 0.04, (B, H, H)))
    poses = torch.zeros(B, 6, dtype=torch.float64)
    poses[:, 2] = torch.as_tensor(rng.uniform(0.0, 0.15, B))
    poses[:, 3:5] = torch.as_tensor(rng.uniform(-0.2, 0.2, (B, 2)))
    poses[:, 5] = torch.as_tensor(rng.uniform(-np.pi, np.pi, B))
    if nan:
        h[:, H // 2 : H // 2 + 4, H // 2 - 3 : H // 2 + 2] = float("nan")
        h[rng.random(h.shape) < 0.05] = float("nan")
    if border:
        poses[:, 0] = 0.5 * (H - 1) * 0.1 - 0.3
    return h, poses


@pytest.mark.parametrize("case", ["interior", "nan_and_border", "shared_map", "float32"])
def test_kkt_kernels_agree_with_torch(case):
    robot = load_robot("tracked_flippers")
    h, poses = _kkt_case(robot, 24, 24, 5, nan=case == "nan_and_border", border=case == "nan_and_border")
    if case == "shared_map":
        h = h[:1]
    if case == "float32":
        h = h.float()
    res = {}
    for be in ("kernels", "torch"):
        hh = h.clone().requires_grad_(True)
        r = kkt_loss(hh, poses, robot, backend=be)
        r.loss.sum().backward()
        res[be] = (r, hh.grad)
    (ra, ga), (rb, gb) = res["kernels"], res["torch"]
    # float64: both solve the inner problem exactly, up to rounding on its scale |b|^2 (the 3 x 3
    # dual systems have entries up to 1 / d_floor^2 = 1e12 beside 1); float32 heights: the torch
    # path interpolates in float32, the kernels in float64
    f64 = h.dtype == torch.float64
    scale = float(rb.b_norm2.max())
    atol = (1e-10 if f64 else 1e-6) * scale
    for f in ("loss", "stationarity", "complementarity", "feasibility", "b_norm2"):
        torch.testing.assert_close(getattr(ra, f), getattr(rb, f), rtol=1e-9 if f64 else 1e-4, atol=atol)
    mg = float(robot.masses.sum()) * 9.81
    torch.testing.assert_close(ra.multipliers, rb.multipliers, rtol=1e-6 if f64 else 1e-2, atol=(1e-8 if f64 else 1e-3) * mg)
    torch.testing.assert_close(ra.d, rb.d, equal_nan=True, rtol=1e-9 if f64 else 1e-5, atol=1e-12 if f64 else 1e-6)
    torch.testing.assert_close(ga, gb, rtol=1e-6 if f64 else 1e-2, atol=(1e-8 if f64 else 1e-3) * float(gb.abs().max()))
    assert ga.abs().sum() > 0
    if case == "nan_and_border":
        assert torch.isnan(ra.d).any() and bool(torch.isfinite(ga).all())


@pytest.mark.parametrize("shared", [False, True])
def test_sparse_heights_gradient_equals_dense(shared):
    robot = load_robot("kkt_reference")
    h, poses = _kkt_case(robot, 8, 30, 9, nan=True)
    if shared:
        h = h[:1]
    hd = h.clone().requires_grad_(True)
    kkt_loss(hd, poses, robot).loss.sum().backward()
    hs = h.clone().requires_grad_(True)
    r = kkt_loss(hs, poses, robot, sparse_grad=True)
    r.loss.sum().backward()
    assert hs.grad.layout == torch.sparse_coo
    assert hs.grad._nnz() <= 4 * robot.n_points * len(poses)
    torch.testing.assert_close(hs.grad.to_dense(), hd.grad, rtol=1e-12, atol=1e-12)
    # a sparse-aware optimiser steps the map and lowers the loss
    opt = torch.optim.SGD([hs], lr=1e-4)
    before = float(r.loss.detach().sum())
    for _ in range(20):
        opt.zero_grad()
        loss = kkt_loss(hs, poses, robot, sparse_grad=True).loss.sum()
        loss.backward()
        opt.step()
    assert float(kkt_loss(hs.detach(), poses, robot).loss.sum()) < 0.9 * before


def test_backend_switch_and_errors(monkeypatch):
    robot = load_robot("kkt_reference")
    h = torch.zeros(1, 16, 16)
    poses = torch.tensor([[0.0, 0.0, 0.1, 0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match=r"backend: expected one of \('auto', 'kernels', 'torch'\), found 'gpu'"):
        kkt_loss(h, poses, robot, backend="gpu")
    with pytest.raises(ValueError, match=r"backend: expected one of .* found 'fast'"):
        solve_pose(h, 0.0, 0.0, 0.0, robot, backend="fast")
    with pytest.raises(ValueError, match=r"sparse_grad: expected False with backend='torch', found True"):
        kkt_loss(h, poses, robot, backend="torch", sparse_grad=True)
    with pytest.raises(ValueError, match=r"sparse_grad: expected False with backend='auto' and poses that require grad, found True"):
        kkt_loss(h, poses.clone().requires_grad_(True), robot, sparse_grad=True)
    assert _kernels.use_kernels("auto") and _kernels.use_kernels("kernels")
    assert not _kernels.use_kernels("torch")
    monkeypatch.setenv("TERRAINSTUDIO_KERNELS", "torch")
    assert not _kernels.available() and not _kernels.use_kernels("auto")
    assert _kernels.use_kernels("kernels")  # asked for by name, it still runs
    # the bad-input messages are the same on both paths
    for be in ("kernels", "torch"):
        with pytest.raises(ValueError, match=r"heights: expected at least one known cell under the robot.*poses \[1\]"):
            solve_pose(torch.zeros(1, 16, 16), [0.0, 50.0], 0.0, 0.0, robot, backend=be)
        with pytest.raises(ValueError, match=r"heights: expected at least one known cell.*samples \[0\]"):
            kkt_loss(torch.full((1, 16, 16), float("nan")), poses, robot, backend=be)
        far = torch.tensor([[1e18, -1e19, 0.1, 0.0, 0.0, 0.0]])  # indices far beyond any integer range
        with pytest.raises(ValueError, match=r"heights: expected at least one known cell.*samples \[0\]"):
            kkt_loss(h, far, robot, backend=be)
        with pytest.raises(ValueError, match=r"heights: expected at least one known cell.*poses \[0\]"):
            solve_pose(h, 1e18, -1e19, 0.0, robot, backend=be)


def test_kernels_release_the_gil(tracked):
    """Two threads solving at once finish with the same results as one after the other."""
    import threading

    heights = _rough((64, 64), 0.05, 3, 4)[None]
    rng = np.random.default_rng(2)
    args = [(rng.uniform(-2, 2, 200), rng.uniform(-2, 2, 200), rng.uniform(-3, 3, 200)) for _ in range(2)]
    ref = [solve_pose(heights, *a, tracked, backend="kernels") for a in args]
    out = [None, None]

    def run(i):
        out[i] = solve_pose(heights, *args[i], tracked, backend="kernels")

    ts = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    for r, o in zip(ref, out):
        np.testing.assert_array_equal(r.roll, o.roll)
        np.testing.assert_array_equal(r.z, o.z)


@pytest.mark.parametrize("per_pose_maps", [False, True])
def test_results_do_not_depend_on_threads(tracked, per_pose_maps):
    """The poses / samples split into contiguous parts on worker threads: bit-identical results."""
    rng = np.random.default_rng(8)
    B = 150
    if per_pose_maps:
        heights = np.stack([_rough((40, 40), 0.04, 2, s) for s in range(B)])
        x, y = rng.uniform(-0.5, 0.5, B), rng.uniform(-0.5, 0.5, B)
    else:
        heights = _rough((64, 64), 0.05, 3, 2)[None]
        x, y = rng.uniform(-2, 2, B), rng.uniform(-2, 2, B)
    yaw = rng.uniform(-np.pi, np.pi, B)
    sols = [solve_pose(heights, x, y, yaw, tracked, backend="kernels", threads=t) for t in (1, 2, 3)]
    for s in sols[1:]:
        for f in ("roll", "pitch", "z", "points_world", "multipliers", "max_violation", "converged", "contact"):
            np.testing.assert_array_equal(getattr(s, f), getattr(sols[0], f))
    robot = load_robot("kkt_reference")
    h, poses = _kkt_case(robot, B, 30, 4, nan=True)
    if not per_pose_maps:
        h = h[:1]
    out = []
    for t in (1, 2, 3):
        hh = h.clone().requires_grad_(True)
        r = kkt_loss(hh, poses, robot, backend="kernels", threads=t)
        r.loss.sum().backward()
        out.append((r.loss.detach(), r.multipliers, hh.grad))
    for o in out[1:]:
        for a, b in zip(o, out[0]):
            assert torch.equal(a, b)
    with pytest.raises(ValueError, match="threads: expected a positive number of threads or None, found 0"):
        solve_pose(heights, x, y, yaw, tracked, threads=0)
    with pytest.raises(ValueError, match="threads: expected a positive number of threads or None, found -1"):
        kkt_loss(h, poses, robot, threads=-1)


def test_tensors_off_the_cpu_get_a_clear_error():
    """The kernels are CPU-only (asked for by name: a clear error); poses and heights share a device."""
    robot = load_robot("kkt_reference")
    h = torch.zeros(1, 16, 16, device="meta")
    poses = torch.tensor([[0.0, 0.0, 0.1, 0.0, 0.0, 0.0]], device="meta")
    with pytest.raises(ValueError, match=r"heights: expected a CPU tensor for backend='kernels', found one on meta .*heights.cpu\(\)"):
        kkt_loss(h, poses, robot, backend="kernels")
    with pytest.raises(ValueError, match=r"poses: expected a tensor on the heights' device cpu, found one on meta"):
        kkt_loss(torch.zeros(1, 16, 16), torch.zeros(1, 6, device="meta"), robot)

