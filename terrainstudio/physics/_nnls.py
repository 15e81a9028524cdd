"""Batched exact NNLS through its three-unknown dual (shared by the KKT-loss and the pose solver).

``min_{lambda >= 0} |b - A lambda|^2 + sum_i D_i lambda_i^2`` with ``A: (B, 3, N)``: see
:mod:`terrainstudio.physics.kkt` for the derivation.
"""

from __future__ import annotations

import torch

__all__ = ["nnls_dual", "GRAVITY"]

GRAVITY = 9.81


def nnls_dual(A: torch.Tensor, b: torch.Tensor, D: torch.Tensor, max_iters: int = 50) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Batched exact solution of ``min_{lambda >= 0} |b - A lambda|^2 + sum_i D_i lambda_i^2``.

    Semismooth Newton on the three-unknown dual (see the module docstring); ``D_i = inf`` removes
    point ``i`` (``lambda_i = 0``).

    Args:
        A: ``(B, 3, N)``; b: ``(B, 3)``; D: ``(B, N)`` > 0 (float64 recommended).

    Returns:
        ``(lambda (B, N), y = b - A lambda (B, 3), iterations)``.
    """
    a0, a1, a2 = A[:, 0], A[:, 1], A[:, 2]
    invD = 1.0 / D  # 0 for removed points
    y = b.clone()
    B = b.shape[0]
    work = torch.arange(B)
    yw, bw = y, b
    a0w, a1w, a2w, iDw = a0, a1, a2, invD
    active_prev = None
    it = 0
    for it in range(1, max_iters + 1):
        s = a0w * yw[:, 0:1] + a1w * yw[:, 1:2] + a2w * yw[:, 2:3]
        act = s > 0
        u = torch.where(act, s * iDw, torch.zeros_like(s))  # lambda(y)
        F0 = yw[:, 0] + (a0w * u).sum(1) - bw[:, 0]
        F1 = yw[:, 1] + (a1w * u).sum(1) - bw[:, 1]
        F2 = yw[:, 2] + (a2w * u).sum(1) - bw[:, 2]
        wgt = torch.where(act, iDw, torch.zeros_like(iDw))
        w0, w1, w2 = wgt * a0w, wgt * a1w, wgt * a2w
        # on the current piece F(y) = J y - b, so the Newton point is J^-1 b: computed directly
        # (not as y - J^-1 F, which would cancel |b|-sized numbers when D is tiny)
        target = _solve_sym3_f64(
            1.0 + (w0 * a0w).sum(1), (w0 * a1w).sum(1), (w0 * a2w).sum(1),
            1.0 + (w1 * a1w).sum(1), (w1 * a2w).sum(1), 1.0 + (w2 * a2w).sum(1),
            bw[:, 0], bw[:, 1], bw[:, 2],
        )
        step = target - yw
        # Armijo backtracking on the dual objective
        psi0 = 0.5 * (yw * yw).sum(1) + 0.5 * (u * s).sum(1) - (bw * yw).sum(1)
        slope = F0 * step[:, 0] + F1 * step[:, 1] + F2 * step[:, 2]
        t = torch.ones(len(yw), dtype=yw.dtype)
        accepted = torch.zeros(len(yw), dtype=torch.bool)
        for _ in range(30):
            yt = yw + t[:, None] * step
            st = a0w * yt[:, 0:1] + a1w * yt[:, 1:2] + a2w * yt[:, 2:3]
            rt = st.clamp_min(0.0)
            psit = 0.5 * (yt * yt).sum(1) + 0.5 * (rt * rt * iDw).sum(1) - (bw * yt).sum(1)
            accepted |= psit <= psi0 + 1e-4 * t * slope + 1e-14 * (1.0 + psi0.abs())
            if bool(accepted.all()):
                break
            t = torch.where(accepted, t, 0.5 * t)
        full = accepted & (t == 1.0)
        yw = torch.where(full[:, None], target, yw + torch.where(accepted, t, torch.zeros_like(t))[:, None] * step)
        st = a0w * yw[:, 0:1] + a1w * yw[:, 1:2] + a2w * yw[:, 2:3]
        act_new = st > 0
        # exact once the active set no longer changes after a full step
        done = (act_new == act).all(1) & (t == 1.0) & accepted
        if bool(done.any()):
            y[work] = yw
            keep = ~done
            if not bool(keep.any()):
                break
            work = work[keep]
            yw, bw = yw[keep], bw[keep]
            a0w, a1w, a2w, iDw = a0w[keep], a1w[keep], a2w[keep], iDw[keep]
    y[work] = yw
    s = a0 * y[:, 0:1] + a1 * y[:, 1:2] + a2 * y[:, 2:3]
    lam = s.clamp_min(0.0) * invD
    return lam, y, it


def _solve_sym3_f64(a, b, c, d, e, f, g0, g1, g2):
    A11 = d * f - e * e
    A12 = c * e - b * f
    A13 = b * e - c * d
    A22 = a * f - c * c
    A23 = b * c - a * e
    A33 = a * d - b * b
    det = a * A11 + b * A12 + c * A13
    return torch.stack(
        [(A11 * g0 + A12 * g1 + A13 * g2) / det, (A12 * g0 + A22 * g1 + A23 * g2) / det, (A13 * g0 + A23 * g1 + A33 * g2) / det], -1
    )
