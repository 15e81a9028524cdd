"""Heightmap geometry: axis order, cell centres, round trips, sampling, robot-centric crop."""

import numpy as np
import pytest
import torch
from scipy.interpolate import RegularGridInterpolator

from terrainstudio.core import Heightmap, sample_bilinear, sample_nearest, world_to_uv
from terrainstudio.core.sampling import uv_to_world


def test_axis0_is_x_axis1_is_y_and_cell_centres():
    hm = Heightmap.zeros((4, 6), resolution=0.5, center=(10.0, -2.0))
    X, Y = hm.cell_centers()
    # x grows along axis 0 only, y along axis 1 only
    assert np.all(np.diff(X, axis=0) == 0.5) and np.all(np.diff(X, axis=1) == 0)
    assert np.all(np.diff(Y, axis=1) == 0.5) and np.all(np.diff(Y, axis=0) == 0)
    # centres are symmetric about the map centre; edges at centre +- n*res/2
    assert X.mean() == pytest.approx(10.0) and Y.mean() == pytest.approx(-2.0)
    assert X[0, 0] == pytest.approx(10.0 - 0.75) and Y[0, 0] == pytest.approx(-2.0 - 1.25)
    assert hm.extent == pytest.approx((9.0, 11.0, -3.5, -0.5))


def test_default_robot_centric_geometry():
    hm = Heightmap.zeros((256, 256), 0.1)
    assert hm.extent == pytest.approx((-12.8, 12.8, -12.8, 12.8))
    # base_link (0, 0) lies on the corner of cells 127 and 128: cell 128 starts there
    i, j, inside = hm.world_to_cell(np.array([[0.0, 0.0], [-1e-9, -1e-9]]))
    assert list(i) == [128, 127] and list(j) == [128, 127] and inside.all()
    np.testing.assert_allclose(hm.cell_to_world(128, 127), [0.05, -0.05])


def test_world_cell_world_round_trip():
    rng = np.random.default_rng(0)
    hm = Heightmap.zeros((50, 70), 0.2, center=(3.0, 4.0))
    i = rng.integers(0, 50, 1000)
    j = rng.integers(0, 70, 1000)
    xy = hm.cell_to_world(i, j)
    i2, j2, inside = hm.world_to_cell(xy + rng.uniform(-0.0999, 0.0999, xy.shape))
    assert inside.all() and np.array_equal(i, i2) and np.array_equal(j, j2)
    # outside points are flagged
    _, _, inside = hm.world_to_cell(np.array([[3.0 + 5.0 + 1e-6, 4.0], [3.0, 4.0 - 7.0 - 1e-6]]))
    assert not inside.any()
    # torch helpers agree and invert
    uv = world_to_uv(torch.tensor(xy), 0.2, (50, 70), (3.0, 4.0))
    np.testing.assert_allclose(uv.numpy(), np.stack([i, j], -1), atol=1e-9)
    np.testing.assert_allclose(uv_to_world(uv, 0.2, (50, 70), (3.0, 4.0)).numpy(), xy, atol=1e-9)


def test_value_at_a_cell_is_read_back_at_its_centre():
    hm = Heightmap.unknown((10, 20), 0.1)
    hm.elevation[3, 17] = 2.5
    assert hm.sample(hm.cell_to_world(3, 17)) == pytest.approx(2.5)
    assert hm.sample(hm.cell_to_world(3, 17), mode="nearest") == pytest.approx(2.5)
    assert np.isnan(hm.sample(hm.cell_to_world(7, 2)))


def test_bilinear_matches_scipy_on_known_grid():
    rng = np.random.default_rng(1)
    g = rng.normal(size=(2, 12, 9))
    uv = rng.uniform(0, [11, 8], size=(2, 300, 2))
    ours = sample_bilinear(torch.tensor(g), torch.tensor(uv)).numpy()
    for b in range(2):
        ref = RegularGridInterpolator((np.arange(12), np.arange(9)), g[b])(uv[b])
        np.testing.assert_allclose(ours[b], ref, atol=1e-12)


def test_bilinear_nan_aware_and_outside():
    g = torch.tensor([[[1.0, 2.0], [float("nan"), 4.0]]], dtype=torch.float64)
    out = sample_bilinear(g, torch.tensor([[[0.5, 0.5], [0.0, 0.0], [1.0, 0.0], [-0.6, 0.0], [1.4, 1.4]]], dtype=torch.float64))
    # centre: mean of the three known corners; at an unknown cell centre: NaN
    assert out[0, 0].item() == pytest.approx((1 + 2 + 4) / 3)
    assert out[0, 1].item() == pytest.approx(1.0)
    assert torch.isnan(out[0, 2]) and torch.isnan(out[0, 3])
    assert out[0, 4].item() == pytest.approx(4.0)  # outer half-cell: one-sided


def test_nearest_picks_containing_cell():
    g = torch.arange(12.0).reshape(1, 3, 4)
    uv = torch.tensor([[[0.49, 0.49], [0.51, 0.49], [2.4, 3.4], [2.6, 0.0]]])
    out = sample_nearest(g, uv)[0]
    assert out[0] == 0 and out[1] == 4 and out[2] == 11 and torch.isnan(out[3])


def test_bilinear_gradcheck():
    rng = np.random.default_rng(2)
    g = torch.tensor(rng.normal(size=(2, 5, 6)), requires_grad=True)
    uv = torch.tensor(rng.uniform(0.1, 3.9, size=(2, 7, 2)), requires_grad=True)
    assert torch.autograd.gradcheck(sample_bilinear, (g, uv))


def test_bad_shapes_name_the_argument():
    with pytest.raises(ValueError, match="grid"):
        sample_bilinear(torch.zeros(3, 3), torch.zeros(1, 2, 2))
    with pytest.raises(ValueError, match="uv"):
        sample_bilinear(torch.zeros(1, 3, 3), torch.zeros(1, 2, 3))
    with pytest.raises(ValueError, match="elevation"):
        Heightmap({"support": np.zeros((2, 2))}, 0.1)
    with pytest.raises(ValueError, match="label"):
        Heightmap({"elevation": np.zeros((2, 2)), "label": np.zeros((3, 2), np.uint8)}, 0.1)


def _world_plane():
    # a world map with an asymmetric plane plus a bump, 0.05 m cells
    return Heightmap.from_function(lambda X, Y: 0.1 * X - 0.05 * Y + 0.3 * np.exp(-((X - 2) ** 2 + (Y + 1) ** 2)),
                                   (400, 400), 0.05, center=(1.0, -0.5))


def test_crop_robot_centric_is_yaw_aligned_and_relative_to_base_link():
    world = _world_plane()
    x, y, z, yaw = 1.5, -0.8, 0.4, 0.7
    crop = world.crop_robot_centric(x, y, z, yaw, shape=(64, 64), resolution=0.1)
    assert crop.frame == "base_link" and crop.shape == (64, 64)
    # a point 1 m ahead of the robot (robot x axis) lies at world (x + cos yaw, y + sin yaw)
    ahead = crop.sample(np.array([1.0, 0.0]))
    expect = world.sample(np.array([x + np.cos(yaw), y + np.sin(yaw)])) - z
    assert ahead == pytest.approx(expect, abs=2e-3)
    left = crop.sample(np.array([0.0, 1.0]))
    expect = world.sample(np.array([x - np.sin(yaw), y + np.cos(yaw)])) - z
    assert left == pytest.approx(expect, abs=2e-3)


def test_crop_and_back():
    world = _world_plane()
    x, y, z, yaw = 0.7, 0.2, -0.1, -2.1
    crop = world.crop_robot_centric(x, y, z, yaw, shape=(80, 80), resolution=0.05)
    # every crop cell, taken back to the world, has the world's height there (plus z)
    pts = crop.points()
    c, s = np.cos(yaw), np.sin(yaw)
    wx = c * pts[:, 0] - s * pts[:, 1] + x
    wy = s * pts[:, 0] + c * pts[:, 1] + y
    np.testing.assert_allclose(pts[:, 2] + z, world.sample(np.stack([wx, wy], -1)), atol=1e-5)
    # and the inverse transform of those world points gives the crop coordinates back
    back = crop.transform_points(np.stack([wx, wy, pts[:, 2] + z], -1), x, y, z, yaw)
    np.testing.assert_allclose(back, pts, atol=1e-9)


def test_crop_outside_world_is_unknown_and_labels_nearest():
    world = Heightmap.zeros((20, 20), 0.1)
    world.layers["label"] = np.zeros((20, 20), np.uint8)
    world.layers["label"][10:, :] = 3  # x >= 0 is class 3
    crop = world.crop_robot_centric(0.0, 0.0, 0.0, 0.0, shape=(40, 40), resolution=0.1)
    assert np.isnan(crop.elevation[0, 0]) and np.isfinite(crop.elevation[20, 20])
    assert crop.layers["label"].dtype == np.uint8
    assert crop.layers["label"][25, 20] == 3 and crop.layers["label"][15, 20] == 0


def test_numpy_sampling_equals_torch_sampling_with_holes():
    rng = np.random.default_rng(5)
    hm = Heightmap({"elevation": rng.normal(size=(30, 40)).astype(np.float32)}, 0.1, center=(0.3, -0.2))
    hm.elevation[rng.random((30, 40)) < 0.3] = np.nan
    xy = rng.uniform([-2, -2.5], [2.6, 2.2], size=(2000, 2))  # inside, near edges and outside
    ours = hm.sample(xy)
    grid = torch.tensor(hm.elevation, dtype=torch.float64)[None]
    ref = sample_bilinear(grid, torch.tensor(hm.world_to_uv(xy))[None])[0].numpy()
    np.testing.assert_array_equal(np.isnan(ours), np.isnan(ref))
    np.testing.assert_allclose(ours[~np.isnan(ours)], ref[~np.isnan(ref)], atol=1e-6)
    near = hm.sample(xy, mode="nearest")
    ref_n = sample_nearest(grid, torch.tensor(hm.world_to_uv(xy))[None])[0].numpy()
    np.testing.assert_array_equal(np.isnan(near), np.isnan(ref_n))
    np.testing.assert_allclose(near[~np.isnan(near)], ref_n[~np.isnan(ref_n)])
