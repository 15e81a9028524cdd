"""Height grids prepared once for many bilinear look-ups (internal to ``terrainstudio.physics``).

:func:`terrainstudio.core.sampling.sample_bilinear` scans the whole ``(B, H, W)`` grid for NaNs on
every call; the pose solver looks heights up ~20 times per solve, so the grid is prepared once,
padded by one cell on every side so that the four corners of any point inside the map are valid
indices. Three layouts, chosen automatically:

* ``coef`` (no unknown cell, small enough): per cell the bilinear coefficients
  ``(a, b, c, d)`` with ``h = a + b du + c dv + d du dv``, one row gather per point; the padding
  replicates the border, which reproduces ``sample_bilinear``'s one-sided interpolation in the
  outer half cell;
* ``dense`` (no unknown cell, large): four value gathers, same padding;
* ``nan`` (some unknown cells): values with NaN -> 0 and a known mask, unknown corners left out
  and the weights of the known ones renormalised.

All three have exactly the semantics of ``sample_bilinear`` (NaN outside the map or where all four
corners are unknown; tested against it in ``tests/test_physics_pose.py``) and use the continuous
indices of :func:`terrainstudio.core.sampling.world_to_uv` (cell centres on integers).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as Fnn

from terrainstudio.core import Heightmap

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
        if self.all_known:
            pad = Fnn.pad(h[:, None], (1, 1, 1, 1), mode="replicate")[:, 0]  # (M, Hp, Wp)
            if M * self.Hp * self.Wp <= _COEF_MAX_CELLS:
                self.mode = "coef"
                v00 = pad
                v10 = torch.roll(pad, -1, 1)  # (i+1, j)
                v01 = torch.roll(pad, -1, 2)  # (i, j+1)
                v11 = torch.roll(pad, (-1, -1), (1, 2))
                self.coef = torch.stack([v00, v10 - v00, v01 - v00, v00 - v10 - v01 + v11], -1).reshape(-1, 4).contiguous()
            else:
                self.mode = "dense"
                self.val = pad.reshape(-1).contiguous()
        else:
            self.mode = "nan"
            val = torch.zeros((M, self.Hp, self.Wp), dtype=dtype)
            kn = torch.zeros((M, self.Hp, self.Wp), dtype=dtype)
            val[:, 1:-1, 1:-1] = torch.where(known, h, torch.zeros((), dtype=dtype))
            kn[:, 1:-1, 1:-1] = known.to(dtype)
            self.val = val.reshape(-1)
            self.known = kn.reshape(-1)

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
        u0 = (-c[:, 0] / self.res + (self.H - 1) / 2.0)[:, None]
        v0 = (-c[:, 1] / self.res + (self.W - 1) / 2.0)[:, None]
        return u0, v0

    def sample_uv(self, u: torch.Tensor, v: torch.Tensor, offset: torch.Tensor, interior: bool = False) -> torch.Tensor:
        """Heights ``(B, N)`` at continuous indices ``u, v: (B, N)`` (NaN where unknown / outside).

        ``interior=True`` promises that every point lies inside the map (skips the checks).
        """
        H, W, Wp = self.H, self.W, self.Wp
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
        if self.mode == "coef":
            cf = self.coef.index_select(0, idx.reshape(-1)).reshape(*idx.shape, 4)
            a, b, c, d = cf.unbind(-1)
            out = a + b * du + (c + d * du) * dv
        elif self.mode == "dense":
            v00 = self.val.take(idx)
            v10 = self.val.take(idx + Wp)
            v01 = self.val.take(idx + 1)
            v11 = self.val.take(idx + (Wp + 1))
            out = v00 + (v10 - v00) * du + ((v01 - v00) + (v00 - v10 - v01 + v11) * du) * dv
        else:
            num = torch.zeros_like(u)
            den = torch.zeros_like(u)
            for dd, wk in ((0, (1 - du) * (1 - dv)), (Wp, du * (1 - dv)), (1, (1 - du) * dv), (Wp + 1, du * dv)):
                ii = idx + dd if dd else idx
                num = num + self.val.take(ii) * wk
                den = den + self.known.take(ii) * wk
            good = den > 1e-9
            out = num / torch.where(good, den, torch.ones_like(den))
            out = torch.where(good if interior else good & inside, out, torch.full_like(out, float("nan")))
            return out
        if not interior:
            out = torch.where(inside, out, torch.full_like(out, float("nan")))
        return out
