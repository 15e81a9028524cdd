"""Digital elevation maps from point clouds (doc 002 sec. 3.1, doc 000 sec. IV-A).

A point cloud is binned into the cells of a :class:`~terrainstudio.core.Heightmap` (geometry of
docs/CONVENTIONS.md: axis 0 along x, axis 1 along y, the cell containing a point is
``floor(u + 0.5)`` with ``u = (x - cx) / res + (H - 1) / 2``). Per cell we keep

* ``count`` (int32): number of points in the cell;
* ``max``: the highest point (the usual "heightmap" of doc 000);
* ``mean`` and ``variance`` (population variance, ddof = 0) of the point heights;
* ``upper = mean + 2 * variance``: doc 002's cell elevation ("the mean elevation of all points
  inside plus two times their variance", taken literally: variance in m^2 added to metres);
* ``elevation``: one of ``max`` / ``mean`` / ``upper`` (``statistic``).

Cells without points are NaN in every float layer and 0 in ``count``.

Ceiling removal (doc 000: "we filter out the ceiling"): points higher than ``robot_z + ceiling``
are dropped before binning. ``robot_z`` may be one number or one per point (so a map built from
the scans of a whole run can drop each scan's ceiling relative to where the robot was then).

Binning is vectorised and copy-free: points outside the map, above the ceiling or non-finite go
to an extra "dump" bin instead of being masked out; ``np.bincount`` gives counts and the first two
moments about a common reference height, and the ufunc ``np.maximum.at`` the maximum (numpy >= 1.25
made ``ufunc.at`` fast: ~5 ms for 1 M points here, faster than sorting + ``np.maximum.reduceat``,
see benchmarks/bench_dem.py).

Example:
    >>> import numpy as np
    >>> pts = np.array([[0.05, 0.05, 1.0], [0.05, 0.05, 3.0]])
    >>> hm = build_dem(pts, resolution=0.1, shape=(2, 2), statistic="mean")
    >>> float(hm.elevation[1, 1]), int(hm.layers["count"][1, 1]), float(hm.layers["upper"][1, 1])
    (2.0, 2, 4.0)
"""

from __future__ import annotations

import numpy as np

from .heightmap import Heightmap

__all__ = ["build_dem", "bin_points", "DEM_STATISTICS"]

DEM_STATISTICS = ("max", "mean", "upper")


def _check_points(points) -> np.ndarray:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points: expected an (N, 3) array of x, y, z (extra columns ignored), found shape {pts.shape}")
    if not np.issubdtype(pts.dtype, np.number):
        raise ValueError(f"points: expected a numeric array, found dtype {pts.dtype}")
    return pts


def bin_points(
    points: np.ndarray,
    resolution: float,
    shape: tuple[int, int],
    center=(0.0, 0.0),
    z_max: float | np.ndarray | None = None,
) -> np.ndarray:
    """Flat cell index of every point; points outside the map get the extra index ``H * W``.

    Args:
        points: ``(N, >=3)`` x, y, z (any float dtype).
        resolution: cell size in metres.
        shape: ``(H, W)``.
        center: ``(cx, cy)`` of the map centre.
        z_max: scalar or ``(N,)``: points with ``z > z_max`` (the ceiling) are also sent to the
            extra index. Points with a non-finite coordinate always are.

    Returns:
        ``flat: (N,) intp`` with ``flat = i * W + j`` for the kept points and ``H * W`` for the
        dropped ones (a "dump" bin, so that no boolean-index copy of the cloud is needed).
    """
    H, W = shape
    # floor(u + 0.5) with u = (x - cx) / res + (H - 1) / 2, in the same floating-point order as
    # Heightmap.world_to_cell so that points on cell edges land in the same cell; in place to
    # avoid temporaries (this is the hot path of build_dem)
    fi = np.subtract(points[:, 0], center[0])
    fi /= resolution
    fi += (H - 1) / 2
    fi += 0.5
    np.floor(fi, out=fi)
    fj = np.subtract(points[:, 1], center[1])
    fj /= resolution
    fj += (W - 1) / 2
    fj += 0.5
    np.floor(fj, out=fj)
    # NaN compares False, so non-finite x / y are dropped here too
    valid = (fi >= 0) & (fi < H) & (fj >= 0) & (fj < W)
    if z_max is not None:
        valid &= points[:, 2] <= z_max  # also drops NaN z
    else:
        valid &= np.isfinite(points[:, 2])
    fi *= W
    fi += fj
    with np.errstate(invalid="ignore"):  # NaN / inf indices are overwritten just below
        flat = fi.astype(np.intp)
    flat[~valid] = H * W
    return flat


def build_dem(
    points: np.ndarray,
    resolution: float,
    shape: tuple[int, int],
    center=(0.0, 0.0),
    frame: str = "map",
    ceiling: float | None = None,
    robot_z: float | np.ndarray | None = None,
    statistic: str = "max",
) -> Heightmap:
    """Bin a point cloud into a DEM with per-cell max, mean, variance, mean + 2 variance and count.

    Args:
        points: ``(N, 3)`` (or ``(N, >=3)``, extra columns such as intensity are ignored) points in
            ``frame``. Points with a non-finite coordinate and points outside the map are ignored.
        resolution: cell size in metres (doc 002 uses 0.1 m).
        shape: ``(H, W)`` cells along x and y.
        center: ``(cx, cy)`` map centre in ``frame``.
        frame: frame name stored in the result (``"map"`` or ``"base_link"``).
        ceiling: if given, points with ``z > robot_z + ceiling`` are dropped first.
        robot_z: robot height the ceiling is relative to: a number, or ``(N,)`` one per point;
            ``None`` means 0 (the base_link height in a robot-centric frame).
        statistic: which layer becomes ``elevation``: ``"max"``, ``"mean"`` or ``"upper"``.

    Returns:
        a :class:`Heightmap` with layers ``elevation``, ``max``, ``mean``, ``variance``, ``upper``
        (float32, NaN where no point fell) and ``count`` (int32). ``meta`` holds ``n_points``
        (points given), ``n_binned`` (points that went into a cell) and ``statistic``.

    Raises:
        ValueError: on a wrong points shape, a bad resolution / shape / center / ceiling, an
            unknown statistic, or a ``robot_z`` array of the wrong length.
    """
    pts = _check_points(points)
    if statistic not in DEM_STATISTICS:
        raise ValueError(f"statistic: expected one of {DEM_STATISTICS}, found {statistic!r}")
    if isinstance(resolution, bool) or not (np.isscalar(resolution) and np.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution: expected a positive number of metres, found {resolution!r}")
    try:
        H, W = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape: expected (H, W) of two positive integers, found {shape!r}") from None
    if H <= 0 or W <= 0 or (H, W) != tuple(shape):
        raise ValueError(f"shape: expected (H, W) of two positive integers, found {tuple(shape)!r}")
    try:
        cx, cy = (float(c) for c in center)
    except (TypeError, ValueError):
        raise ValueError(f"center: expected (cx, cy) of two numbers, found {center!r}") from None
    if not (np.isfinite(cx) and np.isfinite(cy)):
        raise ValueError(f"center: expected finite (cx, cy), found {center!r}")

    n_points = len(pts)
    z_max = None
    if ceiling is not None:
        if isinstance(ceiling, bool) or not np.isscalar(ceiling) or not np.isfinite(ceiling):
            raise ValueError(f"ceiling: expected a finite height in metres or None, found {ceiling!r}")
        rz = 0.0 if robot_z is None else np.asarray(robot_z, np.float64)
        if np.ndim(rz) > 1 or (np.ndim(rz) == 1 and len(rz) != n_points):
            raise ValueError(f"robot_z: expected a number or an ({n_points},) array, found shape {np.shape(rz)}")
        z_max = rz + float(ceiling)

    ncell = H * W
    flat = bin_points(pts, float(resolution), (H, W), (cx, cy), z_max)
    z = np.ascontiguousarray(pts[:, 2], dtype=np.float64)

    count = np.bincount(flat, minlength=ncell + 1)[:ncell]
    has = count > 0
    # one-pass moments about a common reference height: sums of (z - zref) and (z - zref)^2.
    # The reference is a typical height of the cloud so the cancellation in E[d^2] - E[d]^2 is
    # harmless (float64, heights within ~1e3 m of zref: error << 1e-9 m^2).
    head = z[:1024]
    head = head[np.isfinite(head)]
    zref = float(np.median(head)) if len(head) else 0.0
    d = z - zref
    s1 = np.bincount(flat, weights=d, minlength=ncell + 1)[:ncell]
    d *= d
    s2 = np.bincount(flat, weights=d, minlength=ncell + 1)[:ncell]
    mx = np.full(ncell + 1, -np.inf)
    np.maximum.at(mx, flat, z)  # the dump bin ncell absorbs dropped (maybe NaN) points
    mx = mx[:ncell]

    n = np.maximum(count, 1)
    m1 = s1 / n
    var = np.maximum(s2 / n - m1 * m1, 0.0)
    mean = m1 + zref
    mean[~has] = np.nan
    var[~has] = np.nan
    mx[~has] = np.nan
    upper = mean + 2.0 * var

    layers = {
        "max": mx.reshape(H, W).astype(np.float32),
        "mean": mean.reshape(H, W).astype(np.float32),
        "variance": var.reshape(H, W).astype(np.float32),
        "upper": upper.reshape(H, W).astype(np.float32),
        "count": count.reshape(H, W).astype(np.int32),
    }
    layers = {"elevation": layers[statistic].copy(), **layers}
    meta = {"n_points": n_points, "n_binned": int(count.sum()), "statistic": statistic}
    return Heightmap(layers, float(resolution), (cx, cy), frame, meta)
