"""The one grid geometry: cell centres and the NaN-aware bilinear rule in numpy, torch and the
compiled kernels, each against a brute-force loop written from docs/CONVENTIONS.md; poses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from terrainstudio.core import (
    BilinearCorners,
    Heightmap,
    axis_centers,
    cell_to_world,
    matrix_to_pose,
    pose_to_matrix,
    relative_pose,
    robot_centric_xy,
    rpy_to_matrix,
    sample_bilinear,
    sample_bilinear_np,
    sample_nearest_np,
    uv_to_cell,
    world_to_uv,
    world_to_uv_np,
)
from terrainstudio.physics import _kernels


def _loop_bilinear(g: np.ndarray, u: float, v: float) -> float:
    """The rule, one point at a time: corners floor(u) + {0, 1}; unknown / outside corners left out."""
    H, W = g.shape
    if not (-0.5 <= u <= H - 0.5 and -0.5 <= v <= W - 0.5):
        return math.nan
    i0, j0 = math.floor(u), math.floor(v)
    du, dv = u - i0, v - j0
    num = den = 0.0
    for i, j, w in ((i0, j0, (1 - du) * (1 - dv)), (i0 + 1, j0, du * (1 - dv)), (i0, j0 + 1, (1 - du) * dv), (i0 + 1, j0 + 1, du * dv)):
        if 0 <= i < H and 0 <= j < W and math.isfinite(g[i, j]):
            num += w * float(g[i, j])
            den += w
    return num / den if den > 1e-9 else math.nan


def _case(seed: int, nan_fraction: float):
    rng = np.random.default_rng(seed)
    g = rng.normal(0, 1, (2, 11, 9)).astype(np.float32).astype(np.float64)  # exact in a float32 Heightmap too
    g[rng.random(g.shape) < nan_fraction] = np.nan
    uv = rng.uniform(-1.2, 11.2, (2, 300, 2))
    uv[:, :60] = np.round(uv[:, :60] * 2) / 2  # on cell centres and cell edges, the map border included
    uv[:, 60:64] = [[-0.5, -0.5], [10.5, 8.5], [-0.51, 3.0], [3.0, 8.51]]  # exactly on / just past the border
    return g, uv


@pytest.mark.parametrize("nan_fraction", [0.0, 0.3, 0.9])
def test_bilinear_numpy_torch_kernels_equal_a_loop(nan_fraction):
    g, uv = _case(4, nan_fraction)
    ref = np.array([[_loop_bilinear(g[m], u, v) for u, v in uv[m]] for m in range(2)])
    assert np.isfinite(ref).any() and (nan_fraction == 0 or np.isnan(ref).any())
    outs = {
        "numpy": np.stack([sample_bilinear_np(g[m], uv[m]) for m in range(2)]),
        "torch": sample_bilinear(torch.as_tensor(g), torch.as_tensor(uv)).numpy(),
        "torch, one map shared": np.stack([sample_bilinear(torch.as_tensor(g[m : m + 1]), torch.as_tensor(uv[m : m + 1])).numpy()[0] for m in range(2)]),
        "torch, map index": sample_bilinear(torch.as_tensor(g[::-1].copy()), torch.as_tensor(uv), torch.tensor([1, 0])).numpy(),
        "Heightmap.sample": np.stack([Heightmap({"elevation": g[m]}, 1.0).sample(uv[m] - [(11 - 1) / 2, (9 - 1) / 2]) for m in range(2)]),
    }
    if _kernels.available():
        outs["kernels _corners"] = np.array([[_kernels._corners(g, m, u, v, 11, 9)[0] for u, v in uv[m]] for m in range(2)])
        val, coef, allknown = _kernels.padded_grids(g)
        outs["kernels _height (solver)"] = np.array([[_kernels._height(coef, val, allknown, m, u, v, 11, 9) for u, v in uv[m]] for m in range(2)])
    for name, out in outs.items():
        np.testing.assert_array_equal(np.isnan(out), np.isnan(ref), err_msg=name)
        np.testing.assert_allclose(np.nan_to_num(out), np.nan_to_num(ref), atol=1e-12, err_msg=name)


def test_kernel_corner_weights_are_the_renormalised_rule():
    """``_corners`` also returns the weights the KKT backward scatters onto: they sum to 1 over known corners."""
    if not _kernels.available():
        pytest.skip("numba kernels not available")
    g, uv = _case(5, 0.3)
    for u, v in uv[0][:80]:
        h, i0, j0, *w = _kernels._corners(g, 0, u, v, 11, 9)
        if math.isnan(h):
            assert sum(w) == 0
            continue
        vals = [g[0, i0, j0] if w[0] else 0, g[0, i0 + 1, j0] if w[1] else 0, g[0, i0, j0 + 1] if w[2] else 0, g[0, i0 + 1, j0 + 1] if w[3] else 0]
        assert abs(sum(w) - 1) < 1e-12 and abs(sum(a * b for a, b in zip(w, vals)) - h) < 1e-12


def test_bilinear_gradients_reach_known_corners_only():
    g, uv = _case(6, 0.3)
    gt = torch.as_tensor(g).requires_grad_(True)
    uvt = torch.as_tensor(uv).requires_grad_(True)
    out = sample_bilinear(gt, uvt)
    out.nan_to_num(0).sum().backward()
    assert torch.all(gt.grad[torch.isnan(gt)] == 0) and gt.grad.abs().sum() > 0
    assert torch.isfinite(uvt.grad).all()
    assert torch.autograd.gradcheck(lambda h: sample_bilinear(h, torch.as_tensor(uv[:, 64:90])).nan_to_num(0), (gt.detach().clone().requires_grad_(True),))


def test_huge_and_nan_indices_are_outside_not_wrapped():
    g = np.ones((4, 4))
    uv = np.array([[1e30, 1.0], [1.0, -1e30], [np.nan, 1.0], [2**62, 2**62]])
    assert np.isnan(sample_bilinear_np(g, uv)).all()
    assert torch.isnan(sample_bilinear(torch.as_tensor(g)[None], torch.as_tensor(uv)[None])).all()


def test_cell_centres_one_formula_everywhere():
    H, W, res, c = 5, 4, 0.25, (1.0, -2.0)
    X, Y = Heightmap.zeros((H, W), res, c).cell_centers()
    for i in range(H):
        for j in range(W):
            x = c[0] + (i - (H - 1) / 2) * res
            y = c[1] + (j - (W - 1) / 2) * res
            assert (X[i, j], Y[i, j]) == (x, y)
            np.testing.assert_array_equal(cell_to_world(i, j, (H, W), res, c), [x, y])
    np.testing.assert_array_equal(axis_centers(H, res, c[0]), X[:, 0])
    xy = np.stack([X, Y], -1)
    uv = world_to_uv_np(xy, (H, W), res, c)
    np.testing.assert_allclose(uv[..., 0], np.arange(H)[:, None] + 0 * Y, atol=1e-12)
    np.testing.assert_allclose(world_to_uv(torch.as_tensor(xy), res, (H, W), c).numpy(), uv, atol=1e-12)
    i, j, inside = uv_to_cell(uv + 0.49, (H, W))  # a point anywhere in the cell maps to it
    np.testing.assert_array_equal(i, np.arange(H)[:, None] + 0 * j)
    assert inside.all() and not uv_to_cell(np.array([[H - 0.5, 0.0]]), (H, W))[2][0]


def test_robot_centric_xy_and_nearest():
    xy = robot_centric_xy(1.0, 2.0, np.pi / 2, (4, 4), 0.5)
    # the crop cell whose centre is p = (0.75, -0.75) lies at Rz(90 deg) p + (1, 2) = (1.75, 2.75)
    np.testing.assert_allclose(xy[3, 0], [1.75, 2.75], atol=1e-12)
    lab = np.arange(12, dtype=np.int16).reshape(3, 4)
    uv = np.array([[0.49, 0.0], [2.4, 3.4], [2.6, 0.0], [-0.6, 1.0]])
    np.testing.assert_array_equal(sample_nearest_np(lab, uv, 0), [0, 11, 0, 0])
    out = BilinearCorners(uv, (3, 4)).nearest(lab)  # NaN outside: float
    assert np.isnan(out[2:]).all() and out.dtype == np.float64


def test_multichannel_bilinear_equals_per_channel():
    g, uv = _case(7, 0.3)
    c = BilinearCorners(uv[0], (11, 9))
    np.testing.assert_array_equal(c.bilinear(g), np.stack([sample_bilinear_np(g[m], uv[0]) for m in range(2)]))
    with pytest.raises(ValueError, match=r"layer: expected \(\.\.\., 11, 9\)"):
        c.bilinear(np.zeros((3, 3)))


def test_pose_matrix_round_trip_and_relative_pose():
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.normal(0, 5, (20, 3)), rng.uniform(-np.pi, np.pi, 20), rng.uniform(-1.5, 1.5, 20), rng.uniform(-np.pi, np.pi, 20)])
    T = pose_to_matrix(p)
    assert T.shape == (20, 4, 4)
    np.testing.assert_allclose(T[:, :3, :3], rpy_to_matrix(p[:, 3], p[:, 4], p[:, 5]), atol=1e-15)
    np.testing.assert_allclose(matrix_to_pose(T), p, atol=1e-9)
    ref = p[0]
    rel = relative_pose(p, ref)
    # the relative position is the world offset seen from the yaw-aligned frame of ref
    Rz = rpy_to_matrix(0.0, 0.0, ref[5])
    np.testing.assert_allclose(rel[:, :3], (p[:, :3] - ref[:3]) @ Rz, atol=1e-12)
    assert np.all(np.abs(rel[:, 5]) <= np.pi) and np.allclose(rel[0], [0, 0, 0, ref[3], ref[4], 0])
