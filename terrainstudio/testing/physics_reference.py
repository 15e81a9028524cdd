"""An independent reference for the pose solver (for tests and benchmarks, not the product).

:func:`slsqp_rest` minimises doc 000 eq. 5 exactly as written, one pose at a time, with scipy's
SLSQP: the potential energy ``sum_i m_i z_i(q)`` over ``q = (z, roll, pitch)`` (x, y, yaw given)
subject to ``z_i(q) - h(x_i(q), y_i(q)) >= 0`` for every point over a known cell, the heights
looked up bilinearly (NaN-aware, :func:`terrainstudio.core.grid.sample_bilinear_np`) at the
points' *current* positions, so the terrain's slope under a sliding point is part of the
constraint (finite-difference Jacobians). It shares no code with :mod:`terrainstudio.physics`.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize

from terrainstudio.core.grid import sample_bilinear_np, world_to_uv_np
from terrainstudio.core.rotations import rpy_to_matrix

__all__ = ["slsqp_rest", "posed_points"]


def posed_points(P: np.ndarray, x: float, y: float, yaw: float, q) -> np.ndarray:
    """``(N, 3)`` world points of body points ``P (N, 3)`` at ``x, y, yaw`` and ``q = (z, roll, pitch)``."""
    return P @ rpy_to_matrix(q[1], q[2], yaw).T + np.array([x, y, q[0]])


def slsqp_rest(heights: np.ndarray, resolution: float, center, P: np.ndarray, masses: np.ndarray, x: float, y: float, yaw: float, q0,
               maxiter: int = 300) -> tuple[np.ndarray, float, bool]:
    """SLSQP from ``q0 = (z, roll, pitch)``; returns ``(q, energy per unit weight = centre-of-mass z, success)``.

    Args:
        heights: ``(H, W)`` map (NaN unknown) with ``resolution`` and ``center``.
        P: ``(N, 3)`` body points; masses: ``(N,)``.
    """
    h = np.asarray(heights, np.float64)
    w = np.asarray(masses, np.float64) / np.sum(masses)

    def terrain(q):
        pts = posed_points(P, x, y, yaw, q)
        return pts, sample_bilinear_np(h, world_to_uv_np(pts[:, :2], h.shape, resolution, center))

    def energy(q):
        return float(w @ posed_points(P, x, y, yaw, q)[:, 2])

    def clearance(q):
        pts, hh = terrain(q)
        return np.where(np.isfinite(hh), pts[:, 2] - hh, 1.0)  # unknown cells: free

    r = minimize(energy, np.asarray(q0, float), method="SLSQP", constraints=[{"type": "ineq", "fun": clearance}],
                 options={"ftol": 1e-12, "maxiter": maxiter})
    return r.x, float(r.fun), bool(r.success)
