"""DEM from points (doc 002 sec. 3.1, doc 000 sec. IV-A): against brute force and scipy."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import binned_statistic_2d

from terrainstudio.core import Heightmap
from terrainstudio.core.dem import build_dem


def _brute_force(points, resolution, shape, center):
    """Per-cell statistics with plain Python loops (the independent reference)."""
    H, W = shape
    hm = Heightmap.zeros(shape, resolution, center)
    cells: dict[tuple[int, int], list[float]] = {}
    for x, y, z in points[:, :3]:
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            continue
        i, j, inside = hm.world_to_cell(np.array([[x, y]]))
        if not inside[0]:
            continue
        cells.setdefault((int(i[0]), int(j[0])), []).append(float(z))
    ref = {k: np.full(shape, np.nan) for k in ("max", "mean", "variance", "upper")}
    count = np.zeros(shape, int)
    for (i, j), zs in cells.items():
        zs = np.array(zs)
        count[i, j] = len(zs)
        ref["max"][i, j] = zs.max()
        ref["mean"][i, j] = zs.mean()
        ref["variance"][i, j] = zs.var()
        ref["upper"][i, j] = zs.mean() + 2 * zs.var()
    ref["count"] = count
    return ref


@pytest.mark.parametrize("shape,center", [((7, 5), (0.0, 0.0)), ((6, 9), (1.3, -2.2))])
def test_dem_matches_brute_force(shape, center):
    rng = np.random.default_rng(1)
    res = 0.25
    n = 400
    xy = rng.uniform(-1.2, 1.2, (n, 2)) * np.array(shape) * res / 2 + np.array(center)
    z = rng.normal(0.5, 0.3, n)
    pts = np.column_stack([xy, z])
    pts[3, 0] = np.nan  # non-finite points are ignored
    pts[5, 2] = np.inf
    ref = _brute_force(pts, res, shape, center)
    hm = build_dem(pts, res, shape, center)
    assert hm.shape == shape and hm.center == center and hm.resolution == res
    np.testing.assert_array_equal(hm.layers["count"], ref["count"])
    assert hm.layers["count"].dtype == np.int32
    for name in ("max", "mean", "variance", "upper"):
        np.testing.assert_allclose(hm.layers[name], ref[name], atol=2e-6, equal_nan=True, err_msg=name)
        assert hm.layers[name].dtype == np.float32
    np.testing.assert_array_equal(np.isnan(hm.layers["max"]), ref["count"] == 0)
    np.testing.assert_array_equal(hm.elevation, hm.layers["max"])  # default statistic


def test_dem_points_on_cell_edges_follow_world_to_cell():
    hm0 = Heightmap.zeros((4, 4), 0.5)
    xs = np.array([-1.0, -0.5, 0.0, 0.5, 0.999999, -0.25, 0.25])
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    pts = np.column_stack([X.ravel(), Y.ravel(), np.arange(X.size, dtype=float)])
    hm = build_dem(pts, 0.5, (4, 4))
    i, j, inside = hm0.world_to_cell(pts[:, :2])
    expected = np.zeros((4, 4), int)
    np.add.at(expected, (i[inside], j[inside]), 1)
    np.testing.assert_array_equal(hm.layers["count"], expected)


def test_dem_matches_scipy_binned_statistic():
    rng = np.random.default_rng(2)
    shape, res, center = (32, 24), 0.1, (5.0, -3.0)
    hm0 = Heightmap.zeros(shape, res, center)
    x0, x1, y0, y1 = hm0.extent
    n = 20000
    pts = np.column_stack(
        [rng.uniform(x0 - 0.5, x1 + 0.5, n), rng.uniform(y0 - 0.5, y1 + 0.5, n), rng.normal(0.0, 0.2, n) + 10.0]
    )
    hm = build_dem(pts, res, shape, center)
    bins = [np.linspace(x0, x1, shape[0] + 1), np.linspace(y0, y1, shape[1] + 1)]
    for stat, layer in (("max", "max"), ("mean", "mean"), ("count", "count"), ("std", "variance")):
        ref = binned_statistic_2d(pts[:, 0], pts[:, 1], pts[:, 2], statistic=stat, bins=bins).statistic
        if stat == "std":
            ref = ref**2
        if stat == "count":
            np.testing.assert_array_equal(hm.layers[layer], ref)
        else:
            empty = hm.layers["count"] == 0
            ref = np.where(empty, np.nan, ref)
            np.testing.assert_allclose(hm.layers[layer], ref, atol=1e-5, equal_nan=True, err_msg=layer)


def test_dem_statistic_choice_and_upper_formula():
    pts = np.array([[0.05, 0.05, 1.0], [0.05, 0.05, 2.0], [0.05, 0.05, 3.0], [-0.05, -0.05, 0.5]])
    for stat in ("max", "mean", "upper"):
        hm = build_dem(pts, 0.1, (2, 2), statistic=stat)
        np.testing.assert_array_equal(hm.elevation, hm.layers[stat])
        assert hm.meta["statistic"] == stat
    hm = build_dem(pts, 0.1, (2, 2))
    assert hm.layers["mean"][1, 1] == pytest.approx(2.0)
    assert hm.layers["variance"][1, 1] == pytest.approx(2.0 / 3.0)
    assert hm.layers["upper"][1, 1] == pytest.approx(2.0 + 2 * 2.0 / 3.0)
    assert hm.layers["variance"][0, 0] == 0.0 and hm.layers["upper"][0, 0] == 0.5
    assert np.isnan(hm.layers["mean"][0, 1]) and hm.layers["count"][0, 1] == 0


def test_dem_variance_precise_far_from_zero():
    # heights far from the reference height must not lose the small per-cell variance
    rng = np.random.default_rng(3)
    z = 350.0 + rng.normal(0, 1, 1000)
    z[:500] = 1200.0 + rng.normal(0, 0.001, 500)  # a second cluster 850 m away, tiny spread
    pts = np.column_stack([np.r_[np.full(500, 0.05), np.full(500, -0.05)], np.full(1000, 0.05), z])
    hm = build_dem(pts, 0.1, (2, 2))
    assert hm.layers["variance"][1, 1] == pytest.approx(np.var(z[:500]), rel=1e-3)
    assert hm.layers["variance"][0, 1] == pytest.approx(np.var(z[500:]), rel=1e-4)


def test_dem_ceiling_relative_to_robot():
    pts = np.array([[0.0, 0.0, 0.2], [0.0, 0.0, 1.9], [0.0, 0.0, 2.1], [0.3, 0.3, 5.0]])
    hm = build_dem(pts, 0.1, (10, 10), ceiling=1.0, robot_z=1.0)
    i, j, _ = hm.world_to_cell(np.array([[0.0, 0.0], [0.3, 0.3]]))
    assert hm.layers["count"][i[0], j[0]] == 2  # z = 2.1 > 1.0 + 1.0 dropped
    assert hm.layers["max"][i[0], j[0]] == pytest.approx(1.9)
    assert hm.layers["count"][i[1], j[1]] == 0
    assert hm.meta["n_binned"] == 2 and hm.meta["n_points"] == 4
    # robot_z None = 0 (robot-centric frame)
    hm = build_dem(pts, 0.1, (10, 10), ceiling=1.0)
    assert hm.layers["count"].sum() == 1
    # per-point robot heights (one per scan)
    hm = build_dem(pts, 0.1, (10, 10), ceiling=1.0, robot_z=np.array([0.0, 0.0, 2.0, 4.5]))
    assert hm.layers["count"].sum() == 3
    # without a ceiling everything stays
    assert build_dem(pts, 0.1, (10, 10)).layers["count"].sum() == 4


def test_dem_empty_and_extra_columns():
    hm = build_dem(np.zeros((0, 3)), 0.1, (4, 4))
    assert np.isnan(hm.elevation).all() and hm.layers["count"].sum() == 0
    pts4 = np.array([[0.0, 0.0, 1.0, 99.0]], np.float32)  # x, y, z, intensity
    hm = build_dem(pts4, 0.1, (4, 4), frame="base_link")
    assert hm.frame == "base_link" and np.nanmax(hm.elevation) == 1.0


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(points=np.zeros((5, 2))), "points"),
        (dict(points=np.zeros(5)), "points"),
        (dict(resolution=0.0), "resolution"),
        (dict(resolution=-1.0), "resolution"),
        (dict(shape=(0, 4)), "shape"),
        (dict(shape=(4,)), "shape"),
        (dict(statistic="median"), "statistic"),
        (dict(ceiling=float("nan")), "ceiling"),
        (dict(ceiling=1.0, robot_z=np.zeros(3)), "robot_z"),
        (dict(center=(0.0,)), "center"),
    ],
)
def test_dem_bad_input(kwargs, match):
    args = dict(points=np.zeros((5, 3)), resolution=0.1, shape=(4, 4))
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        build_dem(**args)
