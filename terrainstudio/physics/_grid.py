"""Height grids prepared once for many bilinear look-ups (internal to ``terrainstudio.physics``).

The pose solver's torch path looks heights up ~20 times per solve. Fully known grids that are
small enough (``coef``) are prepared once: padded by one cell on every side (the border
replicated, which reproduces the one-sided interpolation in the outer half cell) and packed as
per-cell bilinear coefficients ``(a, b, c, d)`` with ``h = a + b du + c dv + d du dv``, one row
gather per point. Every other grid (unknown cells, or too large to pack) is looked up by the one
NaN-aware torch rule, :func:`terrainstudio.core.sampling.sample_bilinear` (O(points)). Both have
the semantics of ``sample_bilinear`` (tested against it in ``tests/test_physics_pose.py``) and use
the continuous indices of :func:`terrainstudio.core.sampling.world_to_uv` (cell centres on
integers).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as Fnn

from terrainstudio.core import Heightmap
from terrainstudio.core.sampling import sample_bilinear, world_to_uv

__all__ = ["PreparedGrid", "heights_to_tensor"]

_COEF_MAX_CELLS = 1 << 22


def heights_to_tensor(heights, resolution: float, center, dtype=torch.float32, name: str = "heights"):
    """Normalise ``heights`` to a ``(M, H, W)`` tensor, the resolution and ``(M, 2)`` centres.

    ``heights``: ``(B, H, W)`` / ``(H, W)`` tensor or array, a :class:`Heightmap` or a list of them
    (their ``resolution`` and ``center`` override the arguments; a list must share shape and
    resolution).
    """
    if isinstance(heights, Heightmap):
        heights = [heights]
    if isinstance(heights, (list, tuple)) and heights and all(isinstance(h, Heightmap) for h in heights):
        shapes = {h.shape for h in heights}
        ress = {h.resolution for h in heights}
        if len(shapes) != 1 or len(ress) != 1:
            raise ValueError(f"{name}: expected Heightmaps of one shape and resolution, found shapes {sorted(shapes)} resolutions {sorted(ress)}")
        t = torch.as_tensor(np.stack([h.elevation for h in heights]), dtype=dtype)
        c = torch.tensor([h.center for h in heights], dtype=torch.float64)
        return t, float(heights[0].resolution), c
    if isinstance(heights, (list, tuple)):
        raise ValueError(f"{name}: expected a (B, H, W) array/tensor, a Heightmap or a list of Heightmaps, found a list of {len(heights)} other items")
    t = heights if isinstance(heights, torch.Tensor) else torch.as_tensor(np.asarray(heights))
    if not t.dtype.is_floating_point:
        t = t.to(dtype)
    if t.dim() == 2:
        t = t[None]
    if t.dim() != 3 or t.shape[1] < 2 or t.shape[2] < 2:
        raise ValueError(f"{name}: expected shape (B, H, W) with H, W >= 2, found {tuple(t.shape)}")
    if not (np.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution: expected a positive number of metres, found {resolution!r}")
    c = torch.as_tensor(np.asarray(center, np.float64), dtype=torch.float64)
    if c.shape == (2,):
        c = c[None]
    if c.dim() != 2 or c.shape[1] != 2 or c.shape[0] not in (1, t.shape[0]) or not bool(torch.isfinite(c).all()):
        raise ValueError(f"center: expected finite (2,) or ({t.shape[0]}, 2), found {tuple(c.shape)}")
    return t, float(resolution), c


class PreparedGrid:
    """``M`` height grids ready for repeated bilinear look-ups.

    Args:
        heights: ``(M, H, W)`` (M = 1: one map shared by all poses; M = B: one map per pose).
        resolution: cell size (m).
        center: ``(M, 2)`` or ``(1, 2)`` map centres.
        dtype: working dtype.
    """

    def __init__(self, heights: torch.Tensor, resolution: float, center: torch.Tensor, dtype=torch.float32):
        M, H, W = heights.shape
        self.M, self.H, self.W = M, H, W
        self.Hp, self.Wp = H + 2, W + 2
        self.res = float(resolution)
        self.dtype = dtype
        h = heights.detach().to(dtype)
        known = torch.isfinite(h)
        self.any_known = known.reshape(M, -1).any(1)
        self.all_known = bool(known.all())
        self.center = center.to(torch.float64).expand(M, 2) if center.shape[0] == 1 else center.to(torch.float64)
        if self.all_known and M * self.Hp * self.Wp <= _COEF_MAX_CELLS:
            self.mode = "coef"
            pad = Fnn.pad(h[:, None], (1, 1, 1, 1), mode="replicate")[:, 0]  # (M, Hp, Wp)
            v00 = pad
            v10 = torch.roll(pad, -1, 1)  # (i+1, j)
            v01 = torch.roll(pad, -1, 2)  # (i, j+1)
            v11 = torch.roll(pad, (-1, -1), (1, 2))
            self.coef = torch.stack([v00, v10 - v00, v01 - v00, v00 - v10 - v01 + v11], -1).reshape(-1, 4).contiguous()
        else:
            self.mode = "general"
            self.h = h

    def offsets(self, B: int, map_index: torch.Tensor | None = None) -> torch.Tensor:
        """``(B, 1)`` flat offsets of each pose's map."""
        if self.M == 1:
            return torch.zeros((B, 1), dtype=torch.long)
        mi = torch.arange(B) if map_index is None else map_index
        return (mi * (self.Hp * self.Wp)).reshape(-1, 1)

    def origin(self, B: int, map_index: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, 1)`` float64 u and v of the world origin: ``u = x / res + u_origin``."""
        c = self.center if map_index is None else self.center[map_index]
        if c.shape[0] == 1:
            c = c.expand(B, 2)
        uv = world_to_uv(torch.zeros((B, 2), dtype=torch.float64), self.res, (self.H, self.W), c)
        return uv[:, 0:1], uv[:, 1:2]

    def sample_uv(self, u: torch.Tensor, v: torch.Tensor, offset: torch.Tensor, interior: bool = False) -> torch.Tensor:
        """Heights ``(B, N)`` at continuous indices ``u, v: (B, N)`` (NaN where unknown / outside).

        ``interior=True`` promises that every point lies inside the map (skips the checks).
        """
        H, W, Wp = self.H, self.W, self.Wp
        if self.mode == "general":
            index = None if self.M == 1 else offset.reshape(-1) // (self.Hp * self.Wp)
            return sample_bilinear(self.h, torch.stack([u, v], -1), index)
        if not interior:
            inside = (u >= -0.5) & (u <= H - 0.5) & (v >= -0.5) & (v <= W - 0.5)
            u = u.clamp(-1.0, H - 0.01)  # keeps the +1 corner inside the padded grid
            v = v.clamp(-1.0, W - 0.01)
        uc = u + 1.0  # padded index space
        vc = v + 1.0
        i0 = uc.floor()
        j0 = vc.floor()
        du = uc - i0
        dv = vc - j0
        idx = i0.long() * Wp + j0.long()
        if self.M > 1:
            idx = idx + offset
        cf = self.coef.index_select(0, idx.reshape(-1)).reshape(*idx.shape, 4)
        a, b, c, d = cf.unbind(-1)
        out = a + b * du + (c + d * du) * dv
        if not interior:
            out = torch.where(inside, out, torch.full_like(out, float("nan")))
        return out
