"""Gap filling: doc 000's linear-interpolation baseline and doc 002's local plane fit."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import griddata

from terrainstudio.core import Heightmap
from terrainstudio.core.gapfill import fill_heightmap, fill_linear, fill_plane, hole_mask


def _plane(shape=(40, 30), a=0.3, b=0.02, c=-0.05):
    ii, jj = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    return (a + b * ii + c * jj).astype(np.float64)


def _holes(h, rng, frac=0.25):
    out = h.copy()
    out[rng.random(h.shape) < frac] = np.nan
    return out


@pytest.mark.parametrize("fill", [fill_linear, lambda h, m=None: fill_plane(h, max_hole_cells=m)])
def test_plane_recovered_exactly(fill):
    rng = np.random.default_rng(0)
    truth = _plane()
    h = _holes(truth, rng)
    h[10:14, 8:12] = np.nan  # one bigger square hole (16 cells)
    out = fill(h, None)
    known = np.isfinite(out)
    # everything inside the hull of the known cells gets filled, to the plane's value
    assert known[1:-1, 1:-1].all()
    np.testing.assert_allclose(out[known], truth[known], atol=1e-9)
    # known cells untouched
    np.testing.assert_array_equal(out[np.isfinite(h)], h[np.isfinite(h)])


def test_fill_float32_keeps_dtype():
    h = _plane().astype(np.float32)
    h[5, 5] = np.nan
    for fn in (fill_linear, fill_plane):
        out = fn(h)
        assert out.dtype == np.float32 and np.isfinite(out[5, 5])
        assert out[5, 5] == pytest.approx(_plane()[5, 5], abs=1e-5)


def test_hole_size_limit():
    truth = _plane((30, 30))
    h = truth.copy()
    h[5:7, 5:7] = np.nan  # 4 cells
    h[15:20, 15:20] = np.nan  # 25 cells
    h[2, 25] = np.nan  # 1 cell
    h[3, 26] = np.nan  # diagonal neighbour: one 8-connected hole of 2 cells
    m = hole_mask(h, max_hole_cells=4)
    assert m[5:7, 5:7].all() and not m[15:20, 15:20].any() and m[2, 25] and m[3, 26]
    assert hole_mask(h, max_hole_cells=1).sum() == 0
    for fn in (fill_linear, fill_plane):
        out = fn(h, max_hole_cells=4)
        assert np.isfinite(out[5:7, 5:7]).all() and np.isfinite(out[2, 25]) and np.isfinite(out[3, 26])
        assert np.isnan(out[15:20, 15:20]).all(), fn.__name__
        out = fn(h, max_hole_cells=25)
        np.testing.assert_allclose(out, truth, atol=1e-9)
        assert np.isnan(fn(h, max_hole_cells=24)[15:20, 15:20]).all()


def test_linear_matches_scipy_griddata_on_same_points():
    rng = np.random.default_rng(4)
    ii, jj = np.meshgrid(np.arange(48), np.arange(40), indexing="ij")
    truth = np.sin(ii / 5.0) + np.cos(jj / 3.0) + 0.1 * ii
    h = _holes(truth, rng, 0.3)
    out = fill_linear(h)  # max_hole_cells None: every hole; support = known cells near holes
    known = np.isfinite(h)
    from scipy import ndimage

    support = known & ndimage.binary_dilation(~known, structure=np.ones((3, 3), bool), iterations=2)
    ki, kj = np.nonzero(support)
    ti, tj = np.nonzero(~known)
    ref = griddata(np.c_[ki, kj].astype(float), h[ki, kj], np.c_[ti, tj].astype(float), method="linear")
    np.testing.assert_allclose(out[ti, tj], ref, atol=1e-9, equal_nan=True)
    # a linear interpolant is a convex combination of known values
    lo, hi = np.nanmin(h), np.nanmax(h)
    filled = out[~known]
    assert np.all((filled[np.isfinite(filled)] >= lo - 1e-12) & (filled[np.isfinite(filled)] <= hi + 1e-12))


def test_linear_outside_hull_stays_unknown_and_degenerate_inputs():
    h = np.full((10, 10), np.nan)
    h[2:5, 2:5] = 1.0
    out = fill_linear(h)
    assert np.isnan(out[8, 8]) and np.isnan(out[0, 0])
    # no known cell / all collinear: nothing to interpolate, no error
    assert np.isnan(fill_linear(np.full((5, 5), np.nan))).all()
    line = np.full((5, 5), np.nan)
    line[2, :] = 3.0
    np.testing.assert_array_equal(fill_linear(line), line)
    np.testing.assert_array_equal(np.isnan(fill_plane(line, max_hole_cells=None)), np.isnan(line))


def _plane_fit_brute_force(h, radius):
    """One pass of the local plane fit with explicit loops and np.linalg.lstsq."""
    H, W = h.shape
    out = h.copy()
    for i in range(H):
        for j in range(W):
            if np.isfinite(h[i, j]):
                continue
            rows = []
            for di in range(-radius, radius + 1):
                for dj in range(-radius, radius + 1):
                    if di * di + dj * dj > radius * radius:
                        continue
                    a, b = i + di, j + dj
                    if 0 <= a < H and 0 <= b < W and np.isfinite(h[a, b]):
                        rows.append((1.0, di, dj, h[a, b]))
            if len(rows) < 4:
                continue
            r = np.array(rows)
            if np.linalg.matrix_rank(r[:, :3]) < 3:
                continue
            coef = np.linalg.lstsq(r[:, :3], r[:, 3], rcond=None)[0]
            out[i, j] = coef[0]
    return out


def test_plane_fit_matches_brute_force_least_squares():
    rng = np.random.default_rng(5)
    truth = rng.normal(0, 1, (16, 14)).cumsum(0).cumsum(1) * 0.01 + rng.normal(0, 0.02, (16, 14))
    h = _holes(truth, rng, 0.2)
    h[0:3, 0:3] = np.nan  # a corner hole (border handling)
    for radius in (1, 2, 3):
        ref = _plane_fit_brute_force(h, radius)
        out = fill_plane(h, radius_cells=radius, max_hole_cells=None, min_points=4, max_iterations=1)
        np.testing.assert_allclose(out, ref, atol=1e-9, equal_nan=True, err_msg=f"radius {radius}")


def test_plane_fit_iterates_into_holes():
    truth = _plane((30, 30))
    h = truth.copy()
    h[10:18, 10:18] = np.nan  # 64 cells, centre 4 cells from the border
    one = fill_plane(h, radius_cells=2, max_hole_cells=None, max_iterations=1)
    assert np.isnan(one[13, 13]) and np.isfinite(one[10, 10])
    many = fill_plane(h, radius_cells=2, max_hole_cells=None, max_iterations=8)
    np.testing.assert_allclose(many, truth, atol=1e-9)


def test_fill_heightmap_wraps_layers_and_meta():
    truth = _plane((20, 20))
    h = truth.copy()
    h[4:6, 4:6] = np.nan
    hm = Heightmap({"elevation": h, "count": np.ones((20, 20), np.int32)}, 0.1, (1.0, 2.0), "base_link")
    for method in ("linear", "plane"):
        out = fill_heightmap(hm, method=method, max_hole_cells=10)
        assert out is not hm and np.isnan(hm.elevation[4, 4])
        np.testing.assert_allclose(out.elevation, truth, atol=1e-6)
        assert out.center == hm.center and out.frame == "base_link" and "count" in out.layers
        assert out.meta["filled"]["cells"] == 4 and out.meta["filled"]["method"] == method


@pytest.mark.parametrize(
    "call,match",
    [
        (lambda: fill_linear(np.zeros((3, 3, 3))), "heights"),
        (lambda: fill_linear(np.zeros((3, 3), int)), "heights"),
        (lambda: fill_linear(np.zeros((3, 3)), max_hole_cells=-1), "max_hole_cells"),
        (lambda: fill_plane(np.zeros((3, 3)), radius_cells=0), "radius_cells"),
        (lambda: fill_plane(np.zeros((3, 3)), min_points=2), "min_points"),
        (lambda: fill_plane(np.zeros((3, 3)), max_iterations=0), "max_iterations"),
        (lambda: fill_heightmap(np.zeros((3, 3))), "hm"),
        (lambda: fill_heightmap(Heightmap.zeros((3, 3), 0.1), method="cubic"), "method"),
        (lambda: fill_heightmap(Heightmap.zeros((3, 3), 0.1), layer="support"), "layer"),
    ],
)
def test_gapfill_bad_input(call, match):
    with pytest.raises(ValueError, match=match):
        call()
