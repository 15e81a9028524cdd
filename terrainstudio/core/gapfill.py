"""Filling unknown (NaN) cells of heightmaps.

Two methods from the source documents:

* :func:`fill_linear` -- doc 000's "li" baseline: unknown cells are linearly interpolated from the
  known cell centres (piecewise-linear on a Delaunay triangulation, ``scipy.spatial.Delaunay`` with
  vectorised barycentric weights: the values of ``scipy.interpolate.griddata(method="linear")`` on the
  same points; a regular grid has many equally valid Delaunay triangulations, so on curved terrain
  the result depends on which one qhull picks, on a plane it is exact); cells outside the convex hull
  of the known cells stay unknown.
* :func:`fill_plane` -- doc 002 sec. 3.1: "the rest of the missing values is approximated from the
  neighbourhood using a plane fitting": every unknown cell gets the value at its centre of the
  least-squares plane ``z = a + b di + c dj`` through the known cells within ``radius_cells``.
  The normal equations of all cells are built at once with 2-D correlations and solved as one
  batch of 3 x 3 systems.

Both leave *large* holes unknown: a hole is a connected component (8-connectivity) of unknown
cells, and components with more than ``max_hole_cells`` cells are not filled. Holes touching the map
border count like any other.

Example:
    >>> import numpy as np
    >>> h = np.add.outer(np.arange(5.0), 2 * np.arange(5.0))   # the plane z = i + 2 j
    >>> h[2, 2] = np.nan
    >>> float(fill_linear(h)[2, 2]), float(fill_plane(h)[2, 2])
    (6.0, 6.0)
"""

from __future__ import annotations

import numpy as np

from .heightmap import Heightmap

__all__ = ["fill_linear", "fill_plane", "fill_heightmap", "hole_mask", "FILL_METHODS"]

FILL_METHODS = ("linear", "plane")
_EIGHT = np.ones((3, 3), bool)


def _check_heights(heights, name: str = "heights") -> np.ndarray:
    h = np.asarray(heights)
    if h.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D (H, W) array, found shape {h.shape}")
    if not np.issubdtype(h.dtype, np.floating):
        raise ValueError(f"{name}: expected a float array with NaN for unknown cells, found dtype {h.dtype}")
    return h


def _check_max_hole(max_hole_cells) -> int | None:
    if max_hole_cells is None:
        return None
    if isinstance(max_hole_cells, bool) or not isinstance(max_hole_cells, (int, np.integer)) or max_hole_cells < 0:
        raise ValueError(f"max_hole_cells: expected a non-negative integer or None, found {max_hole_cells!r}")
    return int(max_hole_cells)


def hole_mask(heights: np.ndarray, max_hole_cells: int | None = None) -> np.ndarray:
    """Unknown cells that belong to holes small enough to fill.

    Args:
        heights: ``(H, W)`` float, NaN = unknown.
        max_hole_cells: largest hole (connected component of unknown cells, 8-connectivity) that
            is filled; ``None`` = every unknown cell.

    Returns:
        ``(H, W)`` bool.
    """
    from scipy import ndimage

    h = _check_heights(heights)
    mh = _check_max_hole(max_hole_cells)
    unknown = ~np.isfinite(h)
    if mh is None or not unknown.any():
        return unknown
    labels, n = ndimage.label(unknown, structure=_EIGHT)
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    small = sizes <= mh
    small[0] = False
    return small[labels]


def fill_linear(heights: np.ndarray, max_hole_cells: int | None = None) -> np.ndarray:
    """Doc 000's "li" baseline: linear interpolation of unknown cells.

    Piecewise-linear interpolation on the Delaunay triangulation of the known cell centres (in
    cell-index coordinates, so the result does not depend on the resolution). Only the known cells
    within 2 cells (8-neighbourhood) of a hole to fill take part in the triangulation, which keeps it
    small; on a plane the result is exact. Cells outside the convex hull of those known cells, and
    holes larger than ``max_hole_cells``, stay NaN.

    Args:
        heights: ``(H, W)`` float, NaN = unknown.
        max_hole_cells: largest hole that is filled (``None`` = all).

    Returns:
        ``(H, W)`` float array of ``heights``' dtype; known cells unchanged.
    """
    from scipy import ndimage
    from scipy.spatial import Delaunay, QhullError

    h = _check_heights(heights)
    target = hole_mask(h, max_hole_cells)
    out = h.copy()
    known = np.isfinite(h)
    if not target.any() or not known.any():
        return out
    support = known & ndimage.binary_dilation(target, structure=_EIGHT, iterations=2)
    ki, kj = np.nonzero(support)
    if len(ki) < 3:
        return out
    ti, tj = np.nonzero(target)
    pts = np.stack([ki, kj], -1).astype(np.float64)
    q = np.stack([ti, tj], -1).astype(np.float64)
    try:
        tri = Delaunay(pts)
    except QhullError:  # all support cells collinear: no triangle to interpolate in
        return out
    # scipy computes the barycentric transforms of all simplices lazily in a slow loop (~0.4 s
    # for 90k triangles); do it vectorised and hand it to find_simplex.
    V = tri.points[tri.simplices]  # (S, 3, 2)
    a = V[:, 0] - V[:, 2]
    b = V[:, 1] - V[:, 2]
    det = a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_det = np.where(np.abs(det) > 1e-12, 1.0 / det, np.nan)
    T = np.empty((len(V), 3, 2))
    T[:, 0, 0] = b[:, 1] * inv_det
    T[:, 0, 1] = -b[:, 0] * inv_det
    T[:, 1, 0] = -a[:, 1] * inv_det
    T[:, 1, 1] = a[:, 0] * inv_det
    T[:, 2] = V[:, 2]
    try:
        tri._transform = T
    except AttributeError:  # a scipy without the cache attribute: let it compute its own
        T = tri.transform
    simplex = tri.find_simplex(q)
    inside = simplex >= 0
    s_in = simplex[inside]
    Ts = T[s_in]
    lam = np.einsum("nij,nj->ni", Ts[:, :2], q[inside] - Ts[:, 2])
    bary = np.concatenate([lam, 1.0 - lam.sum(1, keepdims=True)], 1)
    zv = h[ki, kj].astype(np.float64)[tri.simplices[s_in]]
    vals = np.full(len(ti), np.nan)
    vals[inside] = (zv * bary).sum(1)
    out[ti, tj] = vals
    return out


def _disk_offsets(radius_cells: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Offsets ``di, dj`` (zero outside the disk) and the disk mask, each ``(2r+1, 2r+1)``."""
    r = int(radius_cells)
    di, dj = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
    inside = di * di + dj * dj <= r * r
    return di * inside, dj * inside, inside


def _plane_pass(
    h: np.ndarray, known: np.ndarray, target: np.ndarray, radius_cells: int, min_points: int
) -> np.ndarray:
    """Plane-fit values at ``target`` cells from ``known`` cells; NaN where under-determined."""
    from scipy import ndimage

    di, dj, disk = _disk_offsets(radius_cells)
    w = known.astype(np.float64)
    z = np.where(known, h, 0.0).astype(np.float64)

    def corr(a, k):
        return ndimage.correlate(a, k.astype(np.float64), mode="constant", cval=0.0)

    k1 = disk.astype(np.float64)
    S = corr(w, k1)
    Si = corr(w, di)
    Sj = corr(w, dj)
    Sii = corr(w, di * di)
    Sij = corr(w, di * dj)
    Sjj = corr(w, dj * dj)
    Sz = corr(z, k1)
    Siz = corr(z, di)
    Sjz = corr(z, dj)

    ti, tj = np.nonzero(target)
    A = np.empty((len(ti), 3, 3))
    A[:, 0, 0] = S[ti, tj]
    A[:, 0, 1] = A[:, 1, 0] = Si[ti, tj]
    A[:, 0, 2] = A[:, 2, 0] = Sj[ti, tj]
    A[:, 1, 1] = Sii[ti, tj]
    A[:, 1, 2] = A[:, 2, 1] = Sij[ti, tj]
    A[:, 2, 2] = Sjj[ti, tj]
    b = np.stack([Sz[ti, tj], Siz[ti, tj], Sjz[ti, tj]], -1)
    # well-posed: enough points and not all on one line (the 3x3 normal matrix is non-singular);
    # condition judged on the scale-free matrix A / S
    n = A[:, 0, 0]
    ok = n >= max(min_points, 3)
    An = A / np.maximum(n, 1.0)[:, None, None]
    det = np.linalg.det(An)
    ok &= det > 1e-9
    vals = np.full(len(ti), np.nan)
    if ok.any():
        sol = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
        vals[ok] = sol[:, 0]  # plane value at the cell itself (offset 0)
    out = np.full(h.shape, np.nan)
    out[ti, tj] = vals
    return out


def fill_plane(
    heights: np.ndarray,
    radius_cells: int = 2,
    max_hole_cells: int | None = 25,
    min_points: int = 4,
    max_iterations: int = 8,
) -> np.ndarray:
    """Doc 002's local plane fitting for small holes.

    Every unknown cell of a hole with at most ``max_hole_cells`` cells gets the value, at its own
    centre, of the least-squares plane ``z = a + b di + c dj`` through the known cells whose centres
    lie within ``radius_cells`` (Euclidean, in cells) of it. A cell with fewer than ``min_points``
    known neighbours, or whose neighbours are collinear, is left for the next pass; each pass treats
    the cells filled by the previous ones as known, so a hole is filled from its border inwards
    (at most ``max_iterations`` passes). On a plane the result is exact.

    Args:
        heights: ``(H, W)`` float, NaN = unknown.
        radius_cells: neighbourhood radius in cells (>= 1).
        max_hole_cells: largest hole that is filled (``None`` = all).
        min_points: fewest known neighbours for a fit (>= 3).
        max_iterations: passes (>= 1).

    Returns:
        ``(H, W)`` float array of ``heights``' dtype; known cells unchanged, cells that could not be
        fitted stay NaN.
    """
    h = _check_heights(heights)
    if isinstance(radius_cells, bool) or not isinstance(radius_cells, (int, np.integer)) or radius_cells < 1:
        raise ValueError(f"radius_cells: expected an integer >= 1, found {radius_cells!r}")
    if isinstance(min_points, bool) or not isinstance(min_points, (int, np.integer)) or min_points < 3:
        raise ValueError(f"min_points: expected an integer >= 3 (a plane has 3 parameters), found {min_points!r}")
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) or max_iterations < 1:
        raise ValueError(f"max_iterations: expected an integer >= 1, found {max_iterations!r}")
    target = hole_mask(h, max_hole_cells)
    out = h.astype(np.float64, copy=True)
    for _ in range(int(max_iterations)):
        if not target.any():
            break
        known = np.isfinite(out)
        vals = _plane_pass(out, known, target, int(radius_cells), int(min_points))
        done = target & np.isfinite(vals)
        if not done.any():
            break
        out[done] = vals[done]
        target &= ~done
    return out.astype(h.dtype, copy=False)


def fill_heightmap(hm: Heightmap, method: str = "linear", layer: str = "elevation", **kwargs) -> Heightmap:
    """A copy of ``hm`` with unknown cells of ``layer`` filled by :func:`fill_linear` or :func:`fill_plane`.

    Args:
        hm: the map (other layers are copied unchanged).
        method: ``"linear"`` or ``"plane"``.
        layer: the layer to fill (default ``elevation``).
        **kwargs: passed to the fill function (``max_hole_cells``, ``radius_cells``, ...).

    Returns:
        a new :class:`Heightmap`; ``meta["filled"]`` records the method, its arguments and the
        number of cells filled.
    """
    if not isinstance(hm, Heightmap):
        raise ValueError(f"hm: expected a Heightmap, found {type(hm).__name__}")
    if method not in FILL_METHODS:
        raise ValueError(f"method: expected one of {FILL_METHODS}, found {method!r}")
    if layer not in hm.layers:
        raise ValueError(f"layer: expected one of the map's layers {sorted(hm.layers)}, found {layer!r}")
    fn = fill_linear if method == "linear" else fill_plane
    before = hm.layers[layer]
    filled = fn(before, **kwargs)
    out = hm.copy()
    out.layers[layer] = filled.astype(before.dtype, copy=False)
    n = int(np.count_nonzero(np.isfinite(filled) & ~np.isfinite(before)))
    out.meta["filled"] = {"method": method, "layer": layer, "cells": n, **{k: v for k, v in kwargs.items()}}
    return out
