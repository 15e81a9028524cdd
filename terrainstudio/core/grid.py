"""Grid geometry in numpy: the one cell-centre formula and the one NaN-aware bilinear rule.

Every numpy module that places cells in the world or samples a layer between cells uses these
functions (the torch versions are :mod:`terrainstudio.core.sampling`, the compiled ones
``_corners`` in :mod:`terrainstudio.physics._kernels`; ``tests/test_core_grid.py`` checks all
three against a brute-force loop). The conventions (docs/CONVENTIONS.md):

* a layer is ``layer[i, j]``, axis 0 along x, axis 1 along y; ``center = (cx, cy)`` is the map
  centre and the centre of cell ``(i, j)`` is ``x = cx + (i - (H - 1) / 2) res``,
  ``y = cy + (j - (W - 1) / 2) res``;
* the continuous index ``u = (x - cx) / res + (H - 1) / 2`` puts cell centres on integers; the
  cell containing a point is ``floor(u + 0.5)``;
* **bilinear, NaN-aware**: the four corners ``floor(u) + {0, 1}`` weighted ``(1 - du) (1 - dv)``
  etc.; corners that are unknown (NaN) or outside the map are left out and the weights of the
  others renormalised; NaN where no corner is left or the point is outside
  ``[-0.5, H - 0.5] x [-0.5, W - 0.5]`` (so the outer half cell interpolates one-sidedly).

Example:
    >>> import numpy as np
    >>> g = np.array([[0.0, 1.0], [2.0, np.nan]])
    >>> float(sample_bilinear_np(g, np.array([0.5, 0.5])))  # the unknown corner is left out
    1.0
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "axis_centers",
    "cell_to_world",
    "world_to_uv_np",
    "uv_to_cell",
    "robot_centric_xy",
    "BilinearCorners",
    "sample_bilinear_np",
    "sample_nearest_np",
]


def axis_centers(n: int, resolution: float, c: float = 0.0) -> np.ndarray:
    """``(n,)`` float64 cell-centre coordinates along one axis of ``n`` cells centred on ``c``."""
    return c + (np.arange(n) - (n - 1) / 2) * resolution


def cell_to_world(i, j, shape: tuple[int, int], resolution: float, center=(0.0, 0.0)) -> np.ndarray:
    """Centres of cells ``(i, j)`` (arrays of one shape ``S``, may be fractional) as ``(*S, 2)`` (x, y)."""
    H, W = shape
    x = center[0] + (np.asarray(i, float) - (H - 1) / 2) * resolution
    y = center[1] + (np.asarray(j, float) - (W - 1) / 2) * resolution
    return np.stack(np.broadcast_arrays(x, y), -1)


def world_to_uv_np(xy, shape: tuple[int, int], resolution: float, center=(0.0, 0.0)) -> np.ndarray:
    """Continuous indices ``(*S, 2)`` of points ``xy: (*S, 2)`` (cell centres at integers)."""
    H, W = shape
    xy = np.asarray(xy, float)
    u = (xy[..., 0] - center[0]) / resolution + (H - 1) / 2
    v = (xy[..., 1] - center[1]) / resolution + (W - 1) / 2
    return np.stack([u, v], -1)


def uv_to_cell(uv, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cell ``(i, j)`` containing each continuous index ``uv: (*S, 2)`` and an inside-the-map mask."""
    H, W = shape
    uv = np.asarray(uv, float)
    # clipped as floats first (to +-2^52, far beyond any map): a huge or NaN coordinate stays
    # outside instead of wrapping around int64 into the map
    lim = float(2**52)
    i = np.nan_to_num(np.floor(uv[..., 0] + 0.5), nan=-lim).clip(-lim, lim).astype(np.int64)
    j = np.nan_to_num(np.floor(uv[..., 1] + 0.5), nan=-lim).clip(-lim, lim).astype(np.int64)
    return i, j, (i >= 0) & (i < H) & (j >= 0) & (j < W)


def robot_centric_xy(x: float, y: float, yaw: float, shape: tuple[int, int], resolution: float) -> np.ndarray:
    """``(H, W, 2)`` world x, y of the cell centres of a robot-centric map at ``(x, y, yaw)``.

    The map's frame is base_link's, yaw-aligned and gravity-aligned, centre ``(0, 0)``: the cell
    whose centre is ``p`` lies at ``Rz(yaw) p + (x, y)``.
    """
    X, Y = np.meshgrid(axis_centers(shape[0], resolution), axis_centers(shape[1], resolution), indexing="ij")
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * X - s * Y + x, s * X + c * Y + y], -1)


class BilinearCorners:
    """The four bilinear corners of points at continuous indices, computed once, applied to any layer.

    Args:
        uv: ``(*S, 2)`` continuous indices into a grid of ``shape``.
        shape: ``(H, W)``.

    Attributes:
        idx: ``(4, n)`` flat indices ``i W + j`` of the corners ``(i0, j0), (i0 + 1, j0),
            (i0, j0 + 1), (i0 + 1, j0 + 1)`` (clipped into the grid), ``inside (4, n)`` whether
            each is in the map, ``w (4, n)`` their plain bilinear weights, ``in_map (n,)``;
            ``n_idx``, ``n_inside (n,)``: the containing cell (nearest rule).
    """

    def __init__(self, uv, shape: tuple[int, int]) -> None:
        H, W = shape
        uv = np.asarray(uv, float)
        self.S = uv.shape[:-1]
        self.grid_shape = (int(H), int(W))
        u, v = uv[..., 0].ravel(), uv[..., 1].ravel()
        u0, v0 = np.floor(u), np.floor(v)
        du, dv = u - u0, v - v0
        with np.errstate(invalid="ignore"):
            u0 = np.nan_to_num(u0, nan=-2.0, posinf=-2.0, neginf=-2.0).clip(-2, H + 1).astype(np.int64)
            v0 = np.nan_to_num(v0, nan=-2.0, posinf=-2.0, neginf=-2.0).clip(-2, W + 1).astype(np.int64)
        ii = u0[None] + np.array([0, 1, 0, 1])[:, None]
        jj = v0[None] + np.array([0, 0, 1, 1])[:, None]
        self.inside = (ii >= 0) & (ii < H) & (jj >= 0) & (jj < W)
        self.idx = np.clip(ii, 0, H - 1) * W + np.clip(jj, 0, W - 1)
        self.w = np.stack([(1 - du) * (1 - dv), du * (1 - dv), (1 - du) * dv, du * dv])
        self.in_map = (u >= -0.5) & (u <= H - 0.5) & (v >= -0.5) & (v <= W - 0.5)
        i, j, self.n_inside = uv_to_cell(np.stack([u, v], -1), shape)
        self.n_idx = np.clip(i, 0, H - 1) * W + np.clip(j, 0, W - 1)

    def _check(self, layer: np.ndarray) -> np.ndarray:
        layer = np.asarray(layer)
        if layer.shape[-2:] != self.grid_shape:
            raise ValueError(f"layer: expected (..., {self.grid_shape[0]}, {self.grid_shape[1]}) like the corners, found {layer.shape}")
        return layer

    def bilinear(self, layer, dtype=np.float64) -> np.ndarray:
        """NaN-aware bilinear values ``(*C, *S)`` of ``layer: (*C, H, W)`` (each channel its own NaNs)."""
        layer = self._check(layer)
        C = layer.shape[:-2]
        vals = layer.reshape(C + (-1,))[..., self.idx].astype(dtype, copy=False)  # (*C, 4, n)
        ok = self.inside & np.isfinite(vals)
        w = np.where(ok, self.w.astype(dtype, copy=False), 0)
        num = (w * np.where(ok, vals, 0)).sum(-2)
        den = w.sum(-2)
        good = self.in_map & (den > 1e-9)
        out = np.full(num.shape, np.nan, dtype)
        out[good] = num[good] / den[good]
        return out.reshape(C + self.S)

    def nearest(self, layer, fill=np.nan) -> np.ndarray:
        """Value ``(*C, *S)`` of the cell containing each point; ``fill`` outside the map."""
        layer = self._check(layer)
        C = layer.shape[:-2]
        out = layer.reshape(C + (-1,))[..., self.n_idx]
        if not np.issubdtype(out.dtype, np.floating) and not float(fill).is_integer():
            out = out.astype(np.float64)
        return np.where(self.n_inside, out, np.asarray(fill, out.dtype)).reshape(C + self.S)


def sample_bilinear_np(layer, uv) -> np.ndarray:
    """NaN-aware bilinear sampling ``(*S,)`` float64 of one ``(H, W)`` layer at ``uv: (*S, 2)``; O(points)."""
    layer = np.asarray(layer)
    return BilinearCorners(uv, layer.shape).bilinear(layer)


def sample_nearest_np(layer, uv, fill=np.nan) -> np.ndarray:
    """Value ``(*S,)`` of the cell containing each point of ``uv: (*S, 2)``; ``fill`` outside."""
    layer = np.asarray(layer)
    return BilinearCorners(uv, layer.shape).nearest(layer, fill)
