"""Polish solved poses to true local minima of eq. 5 on the bilinear terrain (``solve_pose(polish=True)``).

The solver (:mod:`.pose`) freezes the terrain heights within each iteration: its constraint
Jacobian is ``-a_i`` with ``a_i = dz_i / dq`` only, and its ``converged`` test balances the weight
with vertical contact forces. On sloped, rough terrain such a pose can be an equilibrium of the
frozen-height conditions that is not a minimum of eq. 5 itself, where the height under a point
moves with it: ``c_i(q) = h(x_i(q), y_i(q)) - z_i(q)`` has the gradient

    grad c_i = dh/du du_i/dq + dh/dv dv_i/dq - a_i        (q = (z, roll, pitch); x, y, yaw fixed)

(the slope of the bilinear surface under the point times how the point slides over it).

The polish minimises the exterior-penalty merit ``Phi(q) = sum_i w_i z_i + rho / 2 sum_i
max(0, c_i)^2`` with these full gradients: Gauss-Newton steps (``rho sum_{c_i > -delta}
grad c_i grad c_i^T + eps I``), capped, with Armijo backtracking on ``Phi`` evaluated with fresh
look-ups (nothing frozen); where that step fails (typically at a vertex, three or more touching
points holding the pose, which the Gauss-Newton model treats as fixed) the projected gradient
direction of the full-gradient KKT multipliers is taken instead (:func:`_projected_descent`),
and a continuation ``rho = 1e4, 1e5, 1e6`` so that the remaining
penetration is ~``1 / (rho n)``; the pose is then lifted by its largest remaining penetration
(feasible). Everything in float64 torch on the CPU, batched over the poses, the look-up through
:func:`terrainstudio.core.sampling.sample_bilinear` (its ``uv`` gradient gives ``dh/du, dh/dv``).

Its optimality test is the KKT test of eq. 5 with the full gradients: the weight ``b = sum m_i g
a_i`` balanced by non-negative multipliers on the constraint normals ``-grad c_i`` of the contact
points, ``|b - A lambda| / |b| <= KKT_TOL`` (``PoseSolution.stationarity`` of a polished pose).
A minimum on a kink of the bilinear surface (a cell edge under a contact point) may miss it by a
little; ``tests/test_physics_polish.py`` compares the polished poses with scipy's SLSQP on the
exact eq. 5 objective and bilinear heights.
"""

from __future__ import annotations

import numpy as np
import torch

from terrainstudio.core.sampling import sample_bilinear, world_to_uv

from ._nnls import GRAVITY, nnls_dual

__all__ = ["polish_poses", "true_constraints", "true_kkt"]

_RHOS = (1e4, 1e5, 1e6)
_STEP_MAX = torch.tensor([0.05, 0.05, 0.05], dtype=torch.float64)


class _Terrain:
    """Heights ``(M, H, W)`` float64 with the per-pose constants of the constraint functions."""

    def __init__(self, t: torch.Tensor, res: float, cen: torch.Tensor, Pn: np.ndarray, xs, ys, yaws):
        self.h = t.detach().to(torch.float64)
        M, H, W = self.h.shape
        self.res, self.shape = float(res), (H, W)
        B = len(xs)
        self.index = torch.arange(B) if M > 1 else None
        c = cen.to(torch.float64)
        c = c.expand(B, 2) if c.shape[0] == 1 else c
        uv0 = world_to_uv(torch.as_tensor(np.stack([xs, ys], -1), dtype=torch.float64), res, (H, W), c)  # base_link's continuous index
        self.u0, self.v0 = uv0[:, 0:1], uv0[:, 1:2]
        yw = torch.as_tensor(yaws)
        self.cy, self.sy = yw.cos()[:, None], yw.sin()[:, None]
        self.P = torch.as_tensor(np.asarray(Pn, np.float64))  # (1 or B, N, 3)


def true_constraints(ter: _Terrain, q: torch.Tensor, ids: torch.Tensor | None = None, grad: bool = True):
    """``c_i = h_i - z_i`` ``(b, N)`` at ``q = (z, roll, pitch) (b, 3)`` and its full gradient ``(b, N, 3)``.

    Unknown cells: ``c = -inf`` (the point is free) and a zero gradient. Also returns ``a (b, N, 3)``,
    the rows ``dz_i / dq``.
    """
    ids = torch.arange(q.shape[0]) if ids is None else ids
    P = ter.P if ter.P.shape[0] == 1 else ter.P[ids]
    px, py, pz = P[..., 0], P[..., 1], P[..., 2]
    z, roll, pitch = q[:, 0:1], q[:, 1:2], q[:, 2:3]
    cr, sr, cp, sp = roll.cos(), roll.sin(), pitch.cos(), pitch.sin()
    a = sr * py + cr * pz
    xp = cp * px + sp * a  # R_y R_x p: yaw-free x', y', z'
    yp = cr * py - sr * pz
    zp = cp * a - sp * px
    cy, sy = ter.cy[ids], ter.sy[ids]
    inv = 1.0 / ter.res
    u = ter.u0[ids] + (cy * xp - sy * yp) * inv
    v = ter.v0[ids] + (sy * xp + cy * yp) * inv
    uv = torch.stack([u, v], -1)
    if grad:
        uv.requires_grad_(True)
    with torch.enable_grad():
        h = sample_bilinear(ter.h, uv, None if ter.index is None else ter.index[ids])
        if grad:
            (duv,) = torch.autograd.grad(h.nan_to_num(0.0).sum(), uv)
    h = h.detach()
    known = torch.isfinite(h)
    c = torch.where(known, h - (z + zp), torch.full_like(h, -float("inf")))
    A = torch.stack([torch.ones_like(zp), cp * yp, -xp], -1)  # dz_i/dq
    if not grad:
        return c, None, A
    # d(x', y')/d(roll, pitch): dx'/droll = sp y', dx'/dpitch = z', dy'/droll = -a, dy'/dpitch = 0
    dxr, dxp, dyr = sp * yp, zp, -a
    du_r = (cy * dxr - sy * dyr) * inv
    du_p = cy * dxp * inv
    dv_r = (sy * dxr + cy * dyr) * inv
    dv_p = sy * dxp * inv
    gu, gv = duv[..., 0], duv[..., 1]
    G = torch.stack([torch.zeros_like(gu), gu * du_r + gv * dv_r, gu * du_p + gv * dv_p], -1) - A
    G = torch.where(known[..., None], G, torch.zeros_like(G))
    return c, G, A


def _merit(ter, q, ids, w, rho):
    """``Phi(q) (b,)`` with fresh look-ups."""
    c, _, _ = true_constraints(ter, q, ids, grad=False)
    cp = c.clamp_min(0.0)
    return (w * (q[:, 0:1] + _zp(ter, q, ids))).sum(1) + 0.5 * rho * (cp * cp).sum(1)


def _zp(ter, q, ids):
    P = ter.P if ter.P.shape[0] == 1 else ter.P[ids]
    roll, pitch = q[:, 1:2], q[:, 2:3]
    return pitch.cos() * (roll.sin() * P[..., 1] + roll.cos() * P[..., 2]) - pitch.sin() * P[..., 0]


def _armijo(ter, q, ids, step, slope, phi0, w, rho, trials: int = 24):
    """Armijo step lengths ``(b,)`` (1, 1/2, ...; 0 where none passes) with fresh look-ups (nothing frozen)."""
    t_acc = torch.zeros(len(ids), dtype=torch.float64)
    tt = torch.ones(len(ids), dtype=torch.float64)
    pending = torch.ones(len(ids), dtype=torch.bool)
    for _ in range(trials):
        pid = torch.nonzero(pending)[:, 0]
        qt = q[pid] + tt[pid, None] * step[pid]
        ok = _merit(ter, qt, ids[pid], w, rho) <= phi0[pid] + 1e-4 * tt[pid] * slope[pid] + 1e-13 * (1 + phi0[pid].abs())
        t_acc[pid[ok]] = tt[pid[ok]]
        pending[pid[ok]] = False
        tt[pid[~ok]] *= 0.5
        if not bool(pending.any()):
            break
    return t_acc


def _projected_descent(g, g_weight, G, act):
    """The steepest descent direction that keeps every touching point out of the terrain to first order.

    With the touching points' constraint normals ``-grad c_i`` and the weight's gradient ``b``,
    ``lambda* = argmin_{lambda >= 0} |b - A lambda|`` (the full-gradient KKT multipliers) and
    ``d = -(b - A lambda*)``: for ``lambda_i > 0``, ``grad c_i . d = 0``; for the others
    ``grad c_i . d <= 0``; and ``b . d = -|b - A lambda*|^2 < 0`` (the NNLS optimality conditions).
    ``d = 0`` exactly at a KKT point. Returns ``(d capped to the step limits, slope g . d)``; rows whose
    residual is below ``1e-6 |b|`` (already stationary) get a zero direction.
    """
    D = torch.where(act > 0, torch.full_like(act, 1e-12), torch.full_like(act, float("inf")))
    _, y, _ = nnls_dual((-G).transpose(1, 2).contiguous(), g_weight, D)
    d = -y
    big = y.norm(dim=1) > 1e-6 * g_weight.norm(dim=1)
    d = d / (d.abs() / _STEP_MAX).amax(1, keepdim=True).clamp_min(1e-300) * big[:, None].to(d.dtype)  # full step = the cap
    return d, (g * d).sum(1)


def polish_poses(t, res, cen, Pn, masses, xs, ys, yaws, z, roll, pitch, tol: float, max_iters: int = 60):
    """Polish ``(z, roll, pitch)`` (each ``(B,)``) to local minima of eq. 5 with the full gradients.

    Returns ``(z, roll, pitch)`` float64 numpy arrays and the number of iterations of the slowest pose.
    """
    ter = _Terrain(t, res, cen, Pn, xs, ys, yaws)
    B = len(xs)
    q = torch.as_tensor(np.stack([z, roll, pitch], -1), dtype=torch.float64).clone()
    w = torch.as_tensor(np.asarray(masses, np.float64) / np.sum(masses))[None]
    eye = torch.eye(3, dtype=torch.float64)
    delta = 0.1 * tol
    worst = 0
    for rho in _RHOS:
        eps = rho * 1e-6
        ids = torch.arange(B)
        it = 0
        while len(ids) and it < max_iters:
            it += 1
            qw = q[ids]
            c, G, A = true_constraints(ter, qw, ids)
            cpos = c.clamp_min(0.0)
            g = (w[..., None] * A).sum(1) + rho * (cpos[..., None] * G).sum(1)  # (b, 3)
            act = (c > -delta).to(torch.float64)
            Hm = rho * torch.einsum("bn,bni,bnj->bij", act, G, G) + eps * eye
            step = -torch.linalg.solve(Hm, g[..., None])[..., 0]
            step = step / (step.abs() / _STEP_MAX).amax(1, keepdim=True).clamp_min(1.0)
            slope = (g * step).sum(1)
            bad = slope >= 0  # not a descent direction (kinks): steepest descent
            if bool(bad.any()):
                sd = -g / (rho * (act.sum(1, keepdim=True) + 1.0))
                sd = sd / (sd.abs() / _STEP_MAX).amax(1, keepdim=True).clamp_min(1.0)
                step = torch.where(bad[:, None], sd, step)
                slope = (g * step).sum(1)
            phi0 = (w * (qw[:, 0:1] + _zp(ter, qw, ids))).sum(1) + 0.5 * rho * (cpos * cpos).sum(1)
            t_acc = _armijo(ter, qw, ids, step, slope, phi0, w, rho)
            # where the step fails or is tiny (typically a vertex: >= 3 touching points hold the pose in the
            # Gauss-Newton model), the projected gradient of the full-gradient KKT multipliers
            rj = torch.nonzero((t_acc[:, None] * step).abs().amax(1) < 1e-7)[:, 0]
            if len(rj):
                d, dslope = _projected_descent(g[rj], (w[..., None] * A[rj]).sum(1), G[rj], act[rj])
                t_d = _armijo(ter, qw[rj], ids[rj], d, dslope, phi0[rj], w, rho)
                use = t_d > 0
                if bool(use.any()):
                    step, t_acc = step.clone(), t_acc.clone()
                    step[rj[use]] = d[use]
                    t_acc[rj[use]] = t_d[use]
            q[ids] = qw + t_acc[:, None] * step
            moved = (t_acc[:, None] * step).abs().amax(1)
            keep = moved > 1e-10
            ids = ids[keep]
        worst = max(worst, it)
    # feasible: lift each pose by its largest remaining penetration
    c, _, _ = true_constraints(ter, q, None, grad=False)
    lift = c.amax(1).nan_to_num(0.0).clamp_min(0.0)
    lift = torch.where(torch.isfinite(lift), lift, torch.zeros_like(lift))
    q[:, 0] += lift
    return q[:, 0].numpy(), q[:, 1].numpy(), q[:, 2].numpy(), worst


def true_kkt(t, res, cen, Pn, masses, xs, ys, yaws, z, roll, pitch, tol: float):
    """The eq. 5 KKT test with the full constraint gradients at poses ``(z, roll, pitch)``.

    Returns ``(max_violation (B,), contact (B, N), heights (B, N), points (B, N, 3), multipliers (B, N),
    stationarity (B,))`` as float64 numpy arrays (points in the grid frame).
    """
    ter = _Terrain(t, res, cen, Pn, xs, ys, yaws)
    q = torch.as_tensor(np.stack([z, roll, pitch], -1), dtype=torch.float64)
    c, G, A = true_constraints(ter, q)
    zw = q[:, 0:1] + _zp(ter, q, torch.arange(len(xs)))
    fin = torch.isfinite(c)
    h = torch.where(fin, c + zw, torch.full_like(c, float("nan")))
    max_violation = torch.where(fin, c, torch.full_like(c, -float("inf"))).amax(1)
    contact = fin & (c >= -tol)
    mg = torch.as_tensor(np.asarray(masses, np.float64) * GRAVITY)
    b = torch.einsum("bni,n->bi", A, mg)
    An = (-G).transpose(1, 2).contiguous()  # (B, 3, N): the constraint normals, the directions forces push
    D = torch.where(contact, torch.full_like(c, 1e-12), torch.full_like(c, float("inf")))
    lam, resid, _ = nnls_dual(An, b, D)
    stat = resid.norm(dim=1) / b.norm(dim=1)
    # world points
    P = ter.P.expand(len(xs), -1, -1)
    roll_, pitch_ = q[:, 1:2], q[:, 2:3]
    a = roll_.sin() * P[..., 1] + roll_.cos() * P[..., 2]
    xp = pitch_.cos() * P[..., 0] + pitch_.sin() * a
    yp = roll_.cos() * P[..., 1] - roll_.sin() * P[..., 2]
    cy, sy = ter.cy, ter.sy
    pts = torch.stack([torch.as_tensor(xs)[:, None] + cy * xp - sy * yp, torch.as_tensor(ys)[:, None] + sy * xp + cy * yp, zw], -1)
    return max_violation.numpy(), contact.numpy(), h.numpy(), pts.numpy(), lam.numpy(), stat.numpy()
