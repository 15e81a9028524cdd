"""First-principle pose solver (doc 000 eq. 1 and 5), batched in torch.

For B poses at once, given ``x, y, yaw`` (and joint angles), find ``roll, pitch, z`` minimising the
potential energy ``sum_i m_i g [R p_i + t]_z`` subject to ``h(x_i, y_i) - [R p_i + t]_z <= 0``.

Method: **projected Gauss-Newton with an Armijo line search on the exterior quadratic penalty
merit** (doc 000 uses the same merit with steepest descent), over the three unknowns
``q = (z, roll, pitch)``. With normalised weights ``w_i = m_i / sum m`` the merit is
``Phi(q) = sum_i w_i z_i(q) + rho / 2 sum_i max(0, c_i(q))^2``, ``c_i = h_i - z_i``. Per iteration,
for every pose of the batch at once:

1. the points are posed and their terrain heights looked up again (bilinear, NaN-aware): the
   point-cell correspondences are **re-established at every iteration**, as doc 000 requires;
   within the iteration the heights are frozen, so the constraint Jacobian is ``-a_i`` with
   ``a_i = d z_i / d q = (1, cos(pitch) y'_i, -x'_i)`` — exactly the derivative that eq. 3 uses;
2. a Gauss-Newton step ``-(rho sum_{c_i > -delta} a_i a_i^T + eps I)^-1 grad Phi`` (3 x 3,
   closed form), scaled to at most 0.1 rad / 0.2 m;
3. projection: the step stops at the first free point that would reach the terrain (a falling or
   tipping robot lands on its next contact instead of sinking through it);
4. Armijo backtracking on ``Phi`` with the heights of step 1 (no extra look-ups).

A converged pose is a fixed point: optimal for the heights under its own points, i.e. it
satisfies the KKT conditions of eq. 3 with multipliers ``lambda_i = m g rho max(0, c_i)`` (returned
as contact forces in newtons) up to the penalty's violation ``~ 1 / (rho n_contacts)`` m, so
:func:`~terrainstudio.physics.kkt_loss` of a solution is ~0. Start: roll and pitch of a
least-squares plane through the terrain under the robot, z so that no point penetrates. Poses that
converge leave the working batch (the rest is compacted).

Example:
    >>> import numpy as np
    >>> from terrainstudio.robots import load_robot
    >>> robot = load_robot("kkt_reference")
    >>> X = (np.arange(64) - 31.5) * 0.1
    >>> heights = np.tile(0.2 * X[:, None], (1, 64))[None].astype(np.float32)  # slope along x
    >>> sol = solve_pose(heights, x=[0.0], y=[0.0], yaw=[0.0], robot=robot)
    >>> bool(abs(sol.pitch[0] + np.arctan(0.2)) < 1e-3)
    True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ._checks import batch_vector, body_points, check_robot
from ._grid import PreparedGrid, heights_to_tensor
from ._nnls import GRAVITY, nnls_dual

__all__ = ["PoseSolution", "solve_pose", "GRAVITY"]

_TRACE = False  # debugging aid: print the first pose of each iteration
DELTA = 0.1  # "touching" band as a fraction of tol


@dataclass
class PoseSolution:
    """Result of :func:`solve_pose` (numpy arrays, float64).

    Attributes:
        x, y, yaw: ``(B,)`` the given horizontal pose.
        roll, pitch, z: ``(B,)`` the solved attitude and height of base_link (rad, m).
        points_world: ``(B, N, 3)`` the robot's points at the solved pose (grid frame).
        heights: ``(B, N)`` terrain height under each point (NaN = unknown / outside the map).
        contact: ``(B, N)`` supporting points: within ``tol`` of the terrain.
        max_violation: ``(B,)`` largest ``h_i - z_i`` (> 0: penetration; NaN-free).
        converged: ``(B,)`` the KKT conditions hold within tolerance.
        iterations: iterations run (the slowest pose).
        multipliers: ``(B, N)`` KKT multipliers as contact forces in newtons (sum = m g).
    """

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    z: np.ndarray
    points_world: np.ndarray
    heights: np.ndarray
    contact: np.ndarray
    max_violation: np.ndarray
    converged: np.ndarray
    iterations: int
    multipliers: np.ndarray

    def poses(self) -> np.ndarray:
        """``(B, 6)`` ``[x, y, z, roll, pitch, yaw]``."""
        return np.stack([self.x, self.y, self.z, self.roll, self.pitch, self.yaw], -1)


class _Batch:
    """Per-pose constants of the working set (gathered again when the working set shrinks)."""

    def __init__(self, grid: PreparedGrid, P: torch.Tensor, x, y, yaw, zref, idx: torch.Tensor, per_pose_map: bool, radius: float, dtype):
        self.idx = idx
        mi = idx if per_pose_map else None
        u0, v0 = grid.origin(len(idx), mi)
        res = grid.res
        ux = u0 + (torch.as_tensor(x, dtype=torch.float64)[idx] / res)[:, None]  # index of base_link
        vy = v0 + (torch.as_tensor(y, dtype=torch.float64)[idx] / res)[:, None]
        rc = radius / res + 1e-3
        self.interior = bool(((ux - rc >= -0.5) & (ux + rc <= grid.H - 0.5) & (vy - rc >= -0.5) & (vy + rc <= grid.W - 0.5)).all())
        self.ux, self.vy = ux.to(dtype), vy.to(dtype)
        yw = torch.as_tensor(yaw, dtype=torch.float64)[idx]
        self.cy = (yw.cos() / res).to(dtype)[:, None]
        self.sy = (yw.sin() / res).to(dtype)[:, None]
        self.off = grid.offsets(len(idx), mi)
        Pi = P if P.shape[0] == 1 else P[idx]
        self.px, self.py, self.pz = Pi[..., 0], Pi[..., 1], Pi[..., 2]
        self.zref = zref[idx] if zref is not None else None

    def pose_points(self, grid: PreparedGrid, roll, pitch):
        """Heights under the points and the rotated body coordinates for attitudes ``(b, 1)``."""
        cr, sr, cp, sp = roll.cos(), roll.sin(), pitch.cos(), pitch.sin()
        u_ = sr * self.py + cr * self.pz
        v_ = cr * self.py - sr * self.pz
        xp = cp * self.px + sp * u_
        zp = cp * u_ - sp * self.px
        U = self.ux + self.cy * xp - self.sy * v_
        V = self.vy + self.sy * xp + self.cy * v_
        h = grid.sample_uv(U, V, self.off, self.interior)
        return h, xp, v_, zp, cp

    def z_body(self, roll, pitch):
        """Rotated body-point heights ``(b, N)`` (no look-up)."""
        return pitch.cos() * (roll.sin() * self.py + roll.cos() * self.pz) - pitch.sin() * self.px


def _solve_sym3(a, b, c, d, e, f, g0, g1, g2):
    """Solve ``[[a, b, c], [b, d, e], [c, e, f]] x = g`` for batches ``(b,)`` (closed form)."""
    A11 = d * f - e * e
    A12 = c * e - b * f
    A13 = b * e - c * d
    A22 = a * f - c * c
    A23 = b * c - a * e
    A33 = a * d - b * b
    det = a * A11 + b * A12 + c * A13
    x0 = (A11 * g0 + A12 * g1 + A13 * g2) / det
    x1 = (A12 * g0 + A22 * g1 + A23 * g2) / det
    x2 = (A13 * g0 + A23 * g1 + A33 * g2) / det
    return torch.stack([x0, x1, x2], -1)


def solve_pose(
    heights,
    x,
    y,
    yaw,
    robot,
    joint_angles=None,
    resolution: float = 0.1,
    center=(0.0, 0.0),
    tol: float = 1e-3,
    max_iters: int = 50,
    rho: float = 1e4,
    dtype: torch.dtype = torch.float32,
) -> PoseSolution:
    """Rest the robot on the terrain: roll, pitch and z for given x, y, yaw (doc 000 eq. 1, 5).

    Args:
        heights: ``(B, H, W)`` or ``(1, H, W)`` (one map for all poses) tensor/array, a
            :class:`~terrainstudio.core.Heightmap` (shared) or a list of B Heightmaps (their
            resolution and centre override the arguments). Heights are in the grid's frame: for a
            world map ``center`` is the map centre; for a robot-centric map use x = y = yaw = 0 and
            heights relative to base_link. NaN = unknown: points over unknown cells are free.
        x, y, yaw: ``(B,)`` (scalars broadcast) base_link position and heading in the grid frame.
        robot: a :class:`~terrainstudio.robots.RobotModel`.
        joint_angles: ``None`` (the robot's default configuration), a mode name, ``(J,)`` or
            ``(B, J)`` angles (rad).
        resolution: cell size (m); ``center``: ``(cx, cy)`` or ``(B, 2)`` map centre(s).
        tol: feasibility tolerance (m): a converged pose has no point more than ``tol`` below the
            terrain; ``contact`` marks the points within ``tol`` of it.
        max_iters: iteration limit; poses not converged by then have ``converged = False``.
        rho: penalty weight per unit of normalised weight and metre (violation ~ 1/(rho n) m).
        dtype: working dtype (float32 default; float64 for tight tolerances).

    Returns:
        a :class:`PoseSolution`.

    Raises:
        ValueError: bad shapes, NaN / inf poses, an empty robot, or no known cell under a pose.
    """
    robot = check_robot(robot)
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol: expected a positive number of metres, found {tol!r}")
    if int(max_iters) < 1:
        raise ValueError(f"max_iters: expected >= 1, found {max_iters!r}")
    t, res, cen = heights_to_tensor(heights, resolution, center, dtype)
    xs = batch_vector(x, "x")
    B = xs.shape[0]
    ys = batch_vector(y, "y", B)
    yaws = batch_vector(yaw, "yaw", B)
    M = t.shape[0]
    if M not in (1, B):
        raise ValueError(f"heights: expected a batch of 1 or {B} maps (one per pose), found {M}")
    if cen.shape[0] not in (1, M):
        raise ValueError(f"center: expected (2,) or ({M}, 2), found {tuple(cen.shape)}")
    per_pose_map = M > 1
    grid = PreparedGrid(t, res, cen, dtype)
    Pn = body_points(robot, joint_angles, B)
    radius = float(np.linalg.norm(Pn[..., :2], axis=-1).max())
    P = torch.as_tensor(Pn, dtype=dtype)
    N = P.shape[1]
    w = torch.as_tensor(robot.masses / robot.masses.sum(), dtype=dtype)[None]  # (1, N)
    all_idx = torch.arange(B)
    bt = _Batch(grid, P, xs, ys, yaws, None, all_idx, per_pose_map, radius, dtype)

    # ---------------------------------------------------------------- start: plane fit, no penetration
    zero = torch.zeros((B, 1), dtype=dtype)
    h0, _, _, _, _ = bt.pose_points(grid, zero, zero)
    fin = torch.isfinite(h0)
    none = ~fin.any(1)
    if bool(none.any()):
        bad = torch.nonzero(none).flatten()[:5].tolist()
        raise ValueError(
            "heights: expected at least one known cell under the robot, found none (all NaN or outside the map) "
            f"for poses {bad} (x={xs[bad].round(3).tolist()}, y={ys[bad].round(3).tolist()})"
        )
    roll, pitch = _plane_attitude(h0, fin, bt.px.expand(B, N), bt.py.expand(B, N))
    h1, _, _, zp, _ = bt.pose_points(grid, roll, pitch)
    gap = torch.where(torch.isfinite(h1), h1 - zp, torch.full_like(h1, -float("inf"))).amax(1, keepdim=True)
    gap0 = torch.where(fin, h0, torch.full_like(h0, -float("inf"))).amax(1, keepdim=True) - zp.amin(1, keepdim=True)
    zref = torch.where(torch.isfinite(gap), gap, gap0)  # heights are handled relative to it
    bt.zref = zref

    q = torch.cat([torch.zeros_like(zref), roll, pitch], 1)  # (B, 3): (z - zref, roll, pitch)
    converged = torch.zeros(B, dtype=torch.bool)
    eps = rho * 1e-4
    delta = DELTA * tol
    step_max = torch.tensor([0.2, 0.1, 0.1], dtype=dtype)
    step_tol = 0.1 * tol  # rad and m: the pose is within ~step_tol of its fixed point

    work = all_idx
    qa = q.clone()
    it = 0
    for it in range(1, int(max_iters) + 1):
        # 1. re-establish the point-cell correspondences at the current pose
        h, xp, v_, zp, cp = bt.pose_points(grid, qa[:, 1:2], qa[:, 2:3])
        hrel = (h - bt.zref).nan_to_num(nan=-1e3)  # frozen for this iteration; unknown -> free
        zi = qa[:, 0:1] + zp
        c = hrel - zi
        cpos = c.clamp_min(0.0)
        # 2. Gauss-Newton step on the merit (heights frozen)
        ar = cp * v_  # d z_i / d roll
        ap = -xp  # d z_i / d pitch
        m = (c > -delta).to(dtype)
        r = w - rho * cpos
        g0, g1, g2 = r.sum(1), (r * ar).sum(1), (r * ap).sum(1)  # gradient of the merit
        # local model: points within delta of the terrain are treated as touching it
        # (two active-set passes: the second drops the touching points the first would pull down)
        mm = m
        for _pass in range(2):
            mar, map_ = mm * ar, mm * ap
            rm = w - rho * c * mm
            step = -_solve_sym3(
                rho * mm.sum(1) + eps, rho * mar.sum(1), rho * map_.sum(1),
                rho * (mar * ar).sum(1) + eps, rho * (mar * ap).sum(1), rho * (map_ * ap).sum(1) + eps,
                rm.sum(1), (rm * ar).sum(1), (rm * ap).sum(1),
            )
            dz = step[:, 0:1] + ar * step[:, 1:2] + ap * step[:, 2:3]  # linearised vertical motion
            if _pass == 0:
                pull = (mm > 0) & (c - dz <= 0)
                if not bool(pull.any()):
                    break
                mm = mm * (~pull).to(dtype)
        newton = step.abs().amax(1)
        scale = 1.0 / (step.abs() / step_max).amax(1, keepdim=True).clamp_min(1.0)  # keeps the direction
        step = step * scale
        dz = dz * scale
        # 3. projection: stop at the first free point that would reach the terrain
        hit = (m == 0) & (dz < 0)
        # (land it delta deep, so that it is in the touching model of the next iteration)
        t_hit = torch.where(hit, (c - delta) / torch.where(hit, dz, -torch.ones_like(dz)), torch.full_like(dz, 2.0))
        step = step * t_hit.amin(1).clamp(0.0, 1.0)[:, None]
        # 4. Armijo backtracking on the merit
        phi0 = (w * zi).sum(1) + 0.5 * rho * (cpos * cpos).sum(1)
        slope = g0 * step[:, 0] + g1 * step[:, 1] + g2 * step[:, 2]
        uphill = slope > 0  # the touching-model step is not a descent direction: steepest descent
        if bool(uphill.any()):
            sd = -torch.stack([g0, g1, g2], -1) / (rho * (m.sum(1, keepdim=True) + 1.0))
            sd = sd / (sd.abs() / step_max).amax(1, keepdim=True).clamp_min(1.0)
            step = torch.where(uphill[:, None], sd, step)
            slope = torch.where(uphill, g0 * sd[:, 0] + g1 * sd[:, 1] + g2 * sd[:, 2], slope)
        ts = torch.ones(len(qa), dtype=dtype)
        ok_all = torch.zeros(len(qa), dtype=torch.bool)
        for _ in range(6):
            qt = qa + ts[:, None] * step
            zt = qt[:, 0:1] + bt.z_body(qt[:, 1:2], qt[:, 2:3])
            ct = (hrel - zt).clamp_min(0.0)
            phit = (w * zt).sum(1) + 0.5 * rho * (ct * ct).sum(1)
            ok_all |= phit <= phi0 + 1e-4 * ts * slope + 1e-7 * (1.0 + phi0.abs())
            if bool(ok_all.all()):
                break
            ts = torch.where(ok_all, ts, 0.5 * ts)
        step = step * torch.where(ok_all, ts, torch.zeros_like(ts))[:, None]
        viol = c.amax(1)
        done = (viol <= tol) & (newton <= step_tol)
        if _TRACE:
            print(it, "q", qa[:1].tolist(), "g", [g0[0].item(), g1[0].item(), g2[0].item()], "step", step[:1].tolist(), "newton", newton[:1].tolist(), "viol", viol[:1].tolist())
        qa = qa + torch.where(done[:, None], torch.zeros_like(step), step)
        if bool(done.any()):
            q[work] = qa
            converged[work[done]] = True
            keep = ~done
            if not bool(keep.any()):
                break
            if int(keep.sum()) <= 0.75 * len(work):  # compact the working set
                work = work[keep]
                qa = qa[keep]
                bt = _Batch(grid, P, xs, ys, yaws, zref, work, per_pose_map, radius, dtype)
    q[work] = qa

    # ---------------------------------------------------------------- final evaluation
    bt = _Batch(grid, P, xs, ys, yaws, zref, all_idx, per_pose_map, radius, dtype)
    h, xp, v_, zp, _ = bt.pose_points(grid, q[:, 1:2], q[:, 2:3])
    c = (h - zref) - (q[:, 0:1] + zp)
    max_violation = c.nan_to_num(nan=-float("inf")).amax(1)
    contact = torch.isfinite(c) & (c >= -tol)
    z_abs = zref[:, 0].double() + q[:, 0].double()
    yw = torch.as_tensor(yaws)[:, None]
    xpd, vd = xp.double(), v_.double()
    pts = torch.stack(
        [
            yw.cos() * xpd - yw.sin() * vd + torch.as_tensor(xs)[:, None],
            yw.sin() * xpd + yw.cos() * vd + torch.as_tensor(ys)[:, None],
            z_abs[:, None] + zp.double(),
        ],
        -1,
    )
    # multipliers: the KKT inner problem (eq. 4) at the solution, solved exactly
    cd = c.double()
    known = torch.isfinite(cd)
    D = torch.where(known, (cd * cd).clamp_min(1e-12), torch.full_like(cd, float("inf")))
    cpd = q[:, 2:3].double().cos()
    Am = torch.stack([torch.ones_like(xpd), cpd * vd, -xpd], 1)  # (B, 3, N)
    bm = torch.einsum("bkn,n->bk", Am, torch.as_tensor(robot.masses) * GRAVITY)
    lam, _, _ = nnls_dual(Am, bm, D)
    return PoseSolution(
        x=xs,
        y=ys,
        yaw=yaws,
        roll=q[:, 1].double().numpy(),
        pitch=q[:, 2].double().numpy(),
        z=z_abs.numpy(),
        points_world=pts.numpy(),
        heights=h.double().numpy(),
        contact=contact.numpy(),
        max_violation=max_violation.double().numpy(),
        converged=converged.numpy(),
        iterations=it,
        multipliers=lam.numpy(),
    )


def _plane_attitude(h: torch.Tensor, fin: torch.Tensor, px: torch.Tensor, py: torch.Tensor):
    """Roll and pitch ``(B, 1)`` of the least-squares plane ``h = a + b px + c py`` (body axes)."""
    m = fin.to(h.dtype)
    hz = h.nan_to_num(0.0)
    hz = hz - (hz * m).sum(1, keepdim=True) / m.sum(1, keepdim=True).clamp_min(1)
    n = m.sum(1)
    sx, sy = (m * px).sum(1), (m * py).sum(1)
    sxx, syy, sxy = (m * px * px).sum(1), (m * py * py).sum(1), (m * px * py).sum(1)
    sh, shx, shy = (m * hz).sum(1), (m * hz * px).sum(1), (m * hz * py).sum(1)
    ridge = 1e-3 * n.clamp_min(1)
    sol = _solve_sym3(n + 1e-6, sx, sy, sxx + ridge, sxy, syy + ridge, sh, shx, shy)
    b, c = sol[:, 1], sol[:, 2]
    pitch = -torch.atan(b).clamp(-1.2, 1.2)
    roll = torch.asin((c / torch.sqrt(1 + b * b + c * c)).clamp(-0.93, 0.93))
    return roll[:, None], pitch[:, None]
