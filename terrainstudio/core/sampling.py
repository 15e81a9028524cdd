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


def _gather(grid_flat: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor, W: int) -> torch.Tensor:
    return torch.gather(grid_flat, 1, ii * W + jj)


def sample_bilinear(grid: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear interpolation of ``grid`` at continuous indices, NaN-aware and differentiable.

    Unknown cells (NaN) are left out and the weights of the known corners are renormalised, so a
    point next to a hole still gets a value from its known neighbours. The result is NaN where all
    four corners are unknown or where the point lies outside the map (``u < -0.5`` or
    ``u > H - 0.5``, same for ``v``). Points in the outer half-cell interpolate one-sidedly.
    Gradients flow to ``grid`` (known cells only) and to ``uv``.

    Args:
        grid: ``(B, H, W)`` values (float32 or float64).
        uv: ``(B, N, 2)`` continuous indices (see :func:`world_to_uv`).

    Returns:
        ``(B, N)`` sampled values.
    """
    if grid.dim() != 3:
        raise ValueError(f"grid: expected shape (B, H, W), found {tuple(grid.shape)}")
    if uv.dim() != 3 or uv.shape[-1] != 2 or uv.shape[0] != grid.shape[0]:
        raise ValueError(f"uv: expected shape ({grid.shape[0]}, N, 2), found {tuple(uv.shape)}")
    B, H, W = grid.shape
    u, v = uv[..., 0], uv[..., 1]
    u0f, v0f = torch.floor(u), torch.floor(v)
    du, dv = u - u0f, v - v0f
    u0, v0 = u0f.long(), v0f.long()
    flat = grid.reshape(B, H * W)
    known = torch.isfinite(flat)
    flat0 = torch.where(known, flat, torch.zeros((), dtype=flat.dtype, device=flat.device))
    num = torch.zeros_like(u)
    den = torch.zeros_like(u)
    for di, dj, w in ((0, 0, (1 - du) * (1 - dv)), (1, 0, du * (1 - dv)), (0, 1, (1 - du) * dv), (1, 1, du * dv)):
        ii, jj = u0 + di, v0 + dj
        inside = (ii >= 0) & (ii < H) & (jj >= 0) & (jj < W)
        iic, jjc = ii.clamp(0, H - 1), jj.clamp(0, W - 1)
        idx = iic * W + jjc
        val = torch.gather(flat0, 1, idx)
        ok = inside & torch.gather(known, 1, idx)
        wk = torch.where(ok, w, torch.zeros_like(w))
        num = num + wk * val
        den = den + wk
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
