"""Batched, differentiable, NaN-aware grid sampling in torch.

Grid geometry (docs/CONVENTIONS.md): a grid tensor ``grid[b, i, j]`` has axis 1 (``i``) along x and
axis 2 (``j``) along y. The *continuous index* ``(u, v)`` of a point is chosen so that the centre of
cell ``(i, j)`` is exactly at ``(u, v) = (i, j)``:

    u = (x - cx) / res + (H - 1) / 2,    v = (y - cy) / res + (W - 1) / 2

where ``(cx, cy)`` is the map centre. The cell containing a point is ``(floor(u + 0.5), floor(v + 0.5))``.

Example:
    >>> import torch
    >>> g = torch.arange(4.0).reshape(1, 2, 2)        # g[0, i, j] = 2 i + j
    >>> sample_bilinear(g, torch.tensor([[[0.5, 0.5]]]))
    tensor([[1.5000]])
"""

from __future__ import annotations

import torch

__all__ = ["world_to_uv", "uv_to_world", "sample_bilinear", "sample_nearest"]


def world_to_uv(
    xy: torch.Tensor, resolution: float, shape: tuple[int, int], center: torch.Tensor | tuple[float, float] = (0.0, 0.0)
) -> torch.Tensor:
    """World (map-frame) coordinates to continuous cell indices.

    Args:
        xy: ``(..., 2)`` metric coordinates in the map's frame.
        resolution: cell size in metres.
        shape: ``(H, W)`` = (cells along x, cells along y).
        center: ``(2,)`` or broadcastable to ``(..., 2)``: the map centre in the same frame.

    Returns:
        ``(..., 2)`` continuous indices ``(u, v)``; cell centres are at integers.
    """
    c = torch.as_tensor(center, dtype=xy.dtype, device=xy.device)
    half = torch.tensor([(shape[0] - 1) / 2.0, (shape[1] - 1) / 2.0], dtype=xy.dtype, device=xy.device)
    return (xy - c) / resolution + half


def uv_to_world(
    uv: torch.Tensor, resolution: float, shape: tuple[int, int], center: torch.Tensor | tuple[float, float] = (0.0, 0.0)
) -> torch.Tensor:
    """Inverse of :func:`world_to_uv`. ``uv: (..., 2) -> (..., 2)``."""
    c = torch.as_tensor(center, dtype=uv.dtype, device=uv.device)
    half = torch.tensor([(shape[0] - 1) / 2.0, (shape[1] - 1) / 2.0], dtype=uv.dtype, device=uv.device)
    return (uv - half) * resolution + c


def sample_bilinear(grid: torch.Tensor, uv: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
    """Bilinear interpolation of ``grid`` at continuous indices, NaN-aware and differentiable.

    Unknown cells (NaN) are left out and the weights of the known corners are renormalised, so a
    point next to a hole still gets a value from its known neighbours. The result is NaN where all
    four corners are unknown or where the point lies outside the map (``u < -0.5`` or
    ``u > H - 0.5``, same for ``v``). Points in the outer half-cell interpolate one-sidedly.
    Gradients flow to ``grid`` (known cells only) and to ``uv``. Reads only the four corners of
    each point (O(points), not O(cells)); any device (only tensor ops, no host copies).
    The same rule as :func:`terrainstudio.core.grid.sample_bilinear_np` (numpy) and the compiled
    ``_corners`` of :mod:`terrainstudio.physics._kernels` (tested against each other).

    Args:
        grid: ``(M, H, W)`` values (float32 or float64): ``M = B`` (one map per row), ``M = 1``
            (one map shared by every row) or any ``M`` with ``index``.
        uv: ``(B, N, 2)`` continuous indices (see :func:`world_to_uv`).
        index: optional ``(B,)`` long: the map of each row.

    Returns:
        ``(B, N)`` sampled values.
    """
    if grid.dim() != 3:
        raise ValueError(f"grid: expected shape (B, H, W), found {tuple(grid.shape)}")
    M, H, W = grid.shape
    if uv.dim() != 3 or uv.shape[-1] != 2 or (index is None and uv.shape[0] != M and M != 1):
        raise ValueError(f"uv: expected shape ({M}, N, 2), found {tuple(uv.shape)}")
    B = uv.shape[0]
    u, v = uv[..., 0], uv[..., 1]
    u0f, v0f = torch.floor(u.detach()), torch.floor(v.detach())
    du, dv = u - u0f, v - v0f
    # clamp as floats first: a huge or NaN index cannot wrap into the map (such points are outside)
    i0 = torch.nan_to_num(u0f, nan=-2.0).clamp(-2, H + 1).long()
    j0 = torch.nan_to_num(v0f, nan=-2.0).clamp(-2, W + 1).long()
    ii = torch.stack([i0, i0 + 1, i0, i0 + 1], 1)  # (B, 4, N): corners (i, j), (i+1, j), (i, j+1), (i+1, j+1)
    jj = torch.stack([j0, j0, j0 + 1, j0 + 1], 1)
    ok = (ii >= 0) & (ii < H) & (jj >= 0) & (jj < W)
    idx = ii.clamp(0, H - 1) * W + jj.clamp(0, W - 1)
    if index is not None:
        idx = idx + (index.to(idx.device) * (H * W))[:, None, None]
    elif M > 1:
        idx = idx + (torch.arange(B, device=idx.device) * (H * W))[:, None, None]
    val = grid.reshape(-1).take(idx)
    ok = ok & torch.isfinite(val.detach())
    wk = torch.stack([(1 - du) * (1 - dv), du * (1 - dv), (1 - du) * dv, du * dv], 1)
    wk = torch.where(ok, wk, torch.zeros((), dtype=wk.dtype, device=wk.device))
    num = (wk * torch.where(ok, val, torch.zeros((), dtype=val.dtype, device=val.device))).sum(1)
    den = wk.sum(1)
    in_map = (u >= -0.5) & (u <= H - 0.5) & (v >= -0.5) & (v <= W - 0.5)
    good = in_map & (den > 1e-9)
    out = num / torch.where(good, den, torch.ones_like(den))
    return torch.where(good, out, torch.full_like(out, float("nan")))


def sample_nearest(grid: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Value of the cell containing each point (NaN outside the map).

    Args:
        grid: ``(B, H, W)``.
        uv: ``(B, N, 2)`` continuous indices.

    Returns:
        ``(B, N)`` in ``grid``'s dtype (float grids get NaN outside; integer grids get 0).
    """
    B, H, W = grid.shape
    i = torch.floor(uv[..., 0] + 0.5).long()
    j = torch.floor(uv[..., 1] + 0.5).long()
    inside = (i >= 0) & (i < H) & (j >= 0) & (j < W)
    idx = i.clamp(0, H - 1) * W + j.clamp(0, W - 1)
    val = torch.gather(grid.reshape(B, H * W), 1, idx)
    fill = float("nan") if grid.dtype.is_floating_point else 0
    return torch.where(inside, val, torch.full_like(val, fill))
