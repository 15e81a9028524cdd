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
satisfies the KKT conditions of eq. 3 (the contact forces returned are the exact eq. 4 multipliers
over the contact points) up to the penalty's violation ``~ 1 / (rho n_contacts)`` m, so
:func:`~terrainstudio.physics.kkt_loss` of a solution is ~0. Start: roll and pitch of a
least-squares plane through the terrain under the robot, z so that no point penetrates.

Two implementations of this algorithm: compiled CPU kernels (:mod:`._kernels`, numba; the default
for CPU maps, one pose at a time with one pass over the points per iteration, float64) and the
batched torch code below (``backend="torch"``: the reference, and the path without numba). Both
are tested to agree.

Performance of the torch code: poses iterate in a working pool of at most ``chunk`` rows; a pose that converges (or
reaches ``max_iters``) leaves it at once and a queued pose takes its slot, so the batch stays full
and cache-sized and the slow tail costs only its own size. Per iteration all per-point quantities
come from one matrix product (``[p; 1]`` times per-pose coefficients), the heights from one
gather of packed bilinear coefficients, the gradient, normal matrix and right-hand side from one
``bmm``; active sets are float 0/1 indicators (boolean tensor ops are slow on CPU); the Armijo
test of the full step is three ops for all rows, backtracking (from the quadratic-interpolated
step length) runs only for the rejected rows.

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

from . import _kernels
from ._checks import batch_vector, body_points, check_robot
from ._kernels import use_kernels
from ._grid import PreparedGrid, heights_to_tensor
from ._nnls import GRAVITY, nnls_dual
from terrainstudio.core import rpy_to_matrix_torch, world_to_uv_np

__all__ = ["PoseSolution", "solve_pose", "GRAVITY"]

DELTA = 0.1  # "touching" band as a fraction of tol
KKT_TOL = 1e-4  # a converged pose balances its weight with contact forces to 0.01% (relative residual)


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
        converged: ``(B,)`` the returned pose is a constrained optimum within tolerance: no point
            more than ``tol`` below the terrain, and the KKT stationarity of eq. 1 / 5 holds over its
            contact points (``stationarity <= KKT_TOL``).
        stationarity: ``(B,)`` ``|b - A lambda| / |b|``: the relative residual of the force and
            torque balance with the contact forces ``multipliers`` (``b = A m g``; 0 at an exact
            constrained optimum, 1 for a robot with no support).
        iterations: iterations run (the slowest pose).
        multipliers: ``(B, N)`` KKT multipliers as contact forces in newtons (sum = m g), on the
            ``contact`` points only (the inner problem of eq. 4 restricted to them).
        tipped: ``(B,)`` the robot rests upside down or on its side beyond 90 degrees: its body z
            axis points down (``cos(roll) cos(pitch) < 0``, i.e. ``|roll| > 90`` or ``|pitch| > 90``
            degrees). A tipped pose is never ``converged``, however well it balances.
        polished: whether the poses were polished to local minima of eq. 5 (``polish=True``); then
            ``stationarity`` and ``multipliers`` are those of the full-gradient KKT test.

    **What "converged" means.** Without ``polish`` the test is that of the solver's own model: the
    terrain heights under the points frozen, the weight balanced by *vertical* forces
    (``a_i = dz_i / dq``). On steep rough maps such a pose can be a friction-supported equilibrium
    of these frozen-height conditions that is not a minimum of eq. 5 on the bilinear terrain,
    where a point sliding over a slope changes its height: an independent minimiser (SLSQP on the
    exact objective, started at the returned pose) moved 10-20% of the converged poses of rough
    maps, by up to ~20 degrees, lowering the centre of mass by up to ~1 cm. ``polish=True`` adds
    a stage that descends the exact eq. 5 merit with the full constraint gradients (slope of the
    bilinear surface included, :mod:`terrainstudio.physics.polish`) and tests the KKT conditions
    with them; tested against SLSQP (``tests/test_physics_polish.py``).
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
    stationarity: np.ndarray
    tipped: np.ndarray
    polished: bool = False

    def poses(self) -> np.ndarray:
        """``(B, 6)`` ``[x, y, z, roll, pitch, yaw]``."""
        return np.stack([self.x, self.y, self.z, self.roll, self.pitch, self.yaw], -1)


def tipped_over(roll, pitch) -> np.ndarray:
    """``(B,)`` bool: the body z axis points down (``R[2, 2] = cos(roll) cos(pitch) < 0``)."""
    return np.cos(np.asarray(roll, float)) * np.cos(np.asarray(pitch, float)) < 0


def _solution(xs, ys, yaws, z, roll, pitch, pts, heights, contact, max_violation, lam, stat, iterations, tol, polished=False) -> PoseSolution:
    """The :class:`PoseSolution` of either backend (and of the polish): converged and tipped."""
    tipped = tipped_over(roll, pitch)
    return PoseSolution(
        x=xs,
        y=ys,
        yaw=yaws,
        roll=np.asarray(roll, np.float64),
        pitch=np.asarray(pitch, np.float64),
        z=np.asarray(z, np.float64),
        points_world=pts,
        heights=heights,
        contact=contact,
        max_violation=max_violation,
        converged=(max_violation <= tol) & (stat <= KKT_TOL) & ~tipped,
        iterations=int(iterations),
        multipliers=lam,
        stationarity=stat,
        tipped=tipped,
        polished=polished,
    )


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


_SYM_T = torch.tensor([0, 1, 2, 1, 3, 4, 2, 4, 5])
_EYE6 = (1.0, 0.0, 0.0, 1.0, 0.0, 1.0)


class _Problem:
    """Everything fixed during a solve: grid, robot points, per-pose constants.

    Per-pose constants ``K (B, 5)``: ``u, v`` of base_link in the padded index space,
    ``cos(yaw) / res``, ``sin(yaw) / res``, ``zref`` (the start height: heights are handled
    relative to it, so float32 keeps sub-micrometre resolution on world maps).
    """

    def __init__(self, grid: PreparedGrid, Pn: np.ndarray, masses: np.ndarray, xs, ys, yaws, per_pose_map: bool, dtype):
        self.grid, self.dtype = grid, dtype
        B = len(xs)
        self.B = B
        self.N = Pn.shape[1]
        self.PT = torch.as_tensor(np.ascontiguousarray(np.swapaxes(Pn, 1, 2)), dtype=dtype)  # (1 or B, 3, N)
        # [p; 1] (1 or B, 4, N): per-point rows linear in p (plus a constant) are one plain matrix product
        self.PT1 = torch.cat([self.PT, torch.ones_like(self.PT[:, :1])], 1)
        self.shared_points = self.PT.shape[0] == 1
        w = masses / masses.sum()
        self.w = torch.as_tensor(w, dtype=dtype)  # (N,)
        self.com = torch.as_tensor(np.einsum("bkn,n->bk", np.swapaxes(Pn, 1, 2), w), dtype=dtype)  # (1 or B, 3)
        mi = torch.arange(B) if per_pose_map else None
        u0, v0 = grid.origin(B, mi)
        res = grid.res
        ux = u0[:, 0] + torch.as_tensor(xs, dtype=torch.float64) / res
        vy = v0[:, 0] + torch.as_tensor(ys, dtype=torch.float64) / res
        radius = float(np.linalg.norm(Pn[..., :2], axis=-1).max())
        rc = radius / res + 1e-3
        self.interior = bool(((ux - rc >= -0.5) & (ux + rc <= grid.H - 0.5) & (vy - rc >= -0.5) & (vy + rc <= grid.W - 0.5)).all())
        yw = torch.as_tensor(yaws, dtype=torch.float64)
        self.K = torch.stack([ux + 1.0, vy + 1.0, yw.cos() / res, yw.sin() / res, torch.zeros_like(ux)], 1).to(dtype)
        self.off = grid.offsets(B, mi)[:, 0] if per_pose_map else None  # (B,) flat map offsets
        self.fast = grid.mode == "coef" and self.interior

    def rows(self, ids: torch.Tensor, q: torch.Tensor, K: torch.Tensor | None = None) -> torch.Tensor:
        """``(b, 9, N)`` per-point rows at ``q = (z - zref, roll, pitch) (b, 3)`` for poses ``ids``.

        Rows: padded grid indices ``u + 1, v + 1``, ``z`` (absolute), ``1``, ``a_r = dz/droll``,
        ``a_p = dz/dpitch``, then ``a_r^2, a_r a_p, a_p^2``. Rows 0-5 are linear in the body point
        and come out of one matrix product.
        """
        b = q.shape[0]
        N = self.N
        if K is None:
            K = self.K.index_select(0, ids)
        cs = torch.cat([q[:, 1:3].cos(), q[:, 1:3].sin()], 1)
        cr, cp, sr, sp = cs.unbind(1)
        cy, sy = K[:, 2:3], K[:, 3:4]
        z = torch.zeros_like(cr)
        rx = torch.stack([cp, sp * sr, sp * cr], 1)
        ry = torch.stack([z, cr, -sr], 1)
        rz = torch.stack([-sp, cp * sr, cp * cr], 1)
        z3 = torch.zeros_like(rz)
        M = torch.stack([cy * rx - sy * ry, sy * rx + cy * ry, rz, z3, cp[:, None] * ry, -rx, z3, z3, z3], 1)  # (b, 9, 3)
        off = torch.zeros((b, 9, 1), dtype=q.dtype)
        off[:, 0:2, 0] = K[:, 0:2]
        off[:, 2, 0] = q[:, 0] + K[:, 4]
        off[:, 3, 0] = 1.0
        M = torch.cat([M, off], 2)  # (b, 9, 4): coefficients of [p; 1]
        if self.shared_points:
            rows = torch.mm(M.view(-1, 4), self.PT1[0]).view(b, 9, N)
        else:
            rows = torch.bmm(M, self.PT1.index_select(0, ids))
        torch.mul(rows[:, 4], rows[:, 4], out=rows[:, 6])
        torch.mul(rows[:, 4], rows[:, 5], out=rows[:, 7])
        torch.mul(rows[:, 5], rows[:, 5], out=rows[:, 8])
        return rows

    def heights(self, ids: torch.Tensor, rows: torch.Tensor, keep_nan: bool = False) -> torch.Tensor:
        """Terrain heights ``(b, N)`` under the points (unknown -> NaN if ``keep_nan`` else -1e3)."""
        grid = self.grid
        off = None if self.off is None else self.off.index_select(0, ids)
        if self.fast:
            UV = rows[:, 0:2]
            ij = UV.to(torch.int32)  # truncation = floor: padded indices of interior points are > 0
            duv = UV - ij
            base = torch.add(ij[:, 1], ij[:, 0], alpha=grid.Wp)
            if off is not None:
                base = base.long() + off[:, None]
            cf = grid.coef.index_select(0, base.view(-1)).view(*base.shape, 4)
            t = torch.addcmul(cf[..., 1], duv[:, 1], cf[..., 3])
            h = torch.addcmul(cf[..., 0], duv[:, 0], t)
            return torch.addcmul(h, duv[:, 1], cf[..., 2])
        o = torch.zeros((rows.shape[0], 1), dtype=torch.long) if off is None else off[:, None]
        h = grid.sample_uv(rows[:, 0] - 1.0, rows[:, 1] - 1.0, o, self.interior)
        return h if keep_nan else h.nan_to_num(nan=-1e9)  # unknown: far below, the point is free


def _armijo_backtrack(prob: _Problem, ids, h, q, step, phi0, slope, phi1, K, trials: int = 8):
    """Armijo step lengths for the few rows whose full step was rejected; 0 where none passes.

    Trials ``t0 2^-k`` (k = 0..trials-1) at once, ``t0`` the minimiser of the quadratic through
    ``phi(0)``, ``phi'(0)`` and ``phi(1)`` (safeguarded to [1e-4, 0.5]): a GN step much longer than the
    merit's curvature allows (a touching point dropped from the model) is cut in one go.
    """
    b = q.shape[0]
    curv = (phi1 - phi0 - slope).clamp_min(1e-30)
    t0 = (-slope / (2.0 * curv)).clamp(1e-4, 0.5)
    ts = t0[:, None] * (0.5 ** torch.arange(trials, dtype=q.dtype))[None, :]  # (b, k)
    qt = (q[:, None, :] + ts[:, :, None] * step[:, None, :]).reshape(-1, 3)  # (b k, 3)
    idr = ids.repeat_interleave(trials)
    Kr = K.repeat_interleave(trials, 0)
    zt = _z_rows(prob, idr, qt, Kr).view(b, trials, -1)
    ct = (h[:, None, :] - zt).clamp_min_(0.0)
    phit = _merit_lin(prob, idr, qt, Kr).view(b, trials) + 0.5 * prob.rho * (ct * ct).sum(-1)
    ok = phit <= phi0[:, None] + 1e-4 * ts * slope[:, None] + 1e-7 * (1.0 + phi0.abs()[:, None])
    first = ok.to(q.dtype).argmax(1)  # the first (largest) accepted trial
    t = ts.gather(1, first[:, None])[:, 0]
    return t * ok.any(1).to(q.dtype)


def _z_rows(prob: _Problem, ids, q, K):
    """Absolute point heights ``(b, N)`` at attitudes ``q`` (one matrix product)."""
    cs = torch.cat([q[:, 1:3].cos(), q[:, 1:3].sin()], 1)
    cr, cp, sr, sp = cs.unbind(1)
    rz = torch.stack([-sp, cp * sr, cp * cr, q[:, 0] + K[:, 4]], 1)  # coefficients of [p; 1]
    if prob.shared_points:
        return torch.mm(rz, prob.PT1[0])
    return torch.bmm(rz[:, None, :], prob.PT1.index_select(0, ids))[:, 0]


def _merit_lin(prob: _Problem, ids, q, K):
    """``sum_i w_i z_i`` at attitudes ``q`` (through the centre of mass; ``(b,)``)."""
    cs = torch.cat([q[:, 1:3].cos(), q[:, 1:3].sin()], 1)
    cr, cp, sr, sp = cs.unbind(1)
    com = prob.com if prob.shared_points else prob.com.index_select(0, ids)
    return q[:, 0] + K[:, 4] + (-sp * com[:, 0] + cp * sr * com[:, 1] + cp * cr * com[:, 2])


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
    chunk: int = 512,
    backend: str = "auto",
    threads: int | None = None,
    polish: bool = False,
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
        chunk: working-set size: at most this many poses iterate together (converged ones are
            replaced from the queue at once); keeps the per-iteration tensors cache-sized.
        backend: ``"auto"`` (compiled CPU kernels for CPU maps when numba is available, else
            torch), ``"kernels"`` or ``"torch"``: the same algorithm either way (the kernels work in
            float64 whatever ``dtype``; ``dtype`` and ``chunk`` apply to the torch path).
        threads: the kernels' threads (the poses split into contiguous parts); ``None`` follows
            ``torch.get_num_threads()``. Results do not depend on it.
        polish: after the solve, descend the exact eq. 5 merit with the full constraint gradients
            (the bilinear terrain's slope under each point included) to a true local minimum, and
            report the KKT test with those gradients (see :class:`PoseSolution`: without it a
            "converged" pose can be a friction-supported equilibrium of the frozen-height
            conditions). Float64 torch on the CPU: about 100-200x the kernels' solve (94-159 poses/s
            for a 210-point robot in bench_physics).

    Returns:
        a :class:`PoseSolution` (``tipped`` flags poses that came to rest upside down; they are
        not ``converged``).

    Raises:
        ValueError: bad shapes, NaN / inf poses, an empty robot, or no known cell under a pose.
    """
    robot = check_robot(robot)
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol: expected a positive number of metres, found {tol!r}")
    if int(max_iters) < 1:
        raise ValueError(f"max_iters: expected >= 1, found {max_iters!r}")
    if int(chunk) < 1:
        raise ValueError(f"chunk: expected >= 1, found {chunk!r}")
    if threads is not None and int(threads) < 1:
        raise ValueError(f"threads: expected a positive number of threads or None, found {threads!r}")
    t, res, cen = heights_to_tensor(heights, resolution, center, dtype)
    t = t.detach().cpu()  # the solver runs on the CPU (its results are numpy arrays)
    xs = batch_vector(x, "x")
    B = xs.shape[0]
    ys = batch_vector(y, "y", B)
    yaws = batch_vector(yaw, "yaw", B)
    M = t.shape[0]
    if M not in (1, B):
        raise ValueError(f"heights: expected a batch of 1 or {B} maps (one per pose), found {M}")
    if cen.shape[0] not in (1, M):
        raise ValueError(f"center: expected (2,) or ({M}, 2), found {tuple(cen.shape)}")
    Pn = body_points(robot, joint_angles, B)
    if use_kernels(backend):
        sol = _solve_pose_kernels(t, res, cen, Pn, robot, xs, ys, yaws, float(tol), int(max_iters), float(rho), threads)
    else:
        sol = _solve_pose_torch(t, res, cen, Pn, robot, xs, ys, yaws, float(tol), int(max_iters), float(rho), dtype, int(chunk))
    return _polish(sol, t, res, cen, Pn, robot, float(tol)) if polish else sol


def _polish(sol: PoseSolution, t, res, cen, Pn, robot, tol) -> PoseSolution:
    """:func:`solve_pose`'s ``polish`` stage (:mod:`.polish`)."""
    from .polish import polish_poses, true_kkt

    masses = np.asarray(robot.masses, np.float64)
    z, roll, pitch, iters = polish_poses(t, res, cen, Pn, masses, sol.x, sol.y, sol.yaw, sol.z, sol.roll, sol.pitch, tol)
    viol, contact, heights, pts, lam, stat = true_kkt(t, res, cen, Pn, masses, sol.x, sol.y, sol.yaw, z, roll, pitch, tol)
    return _solution(sol.x, sol.y, sol.yaw, z, roll, pitch, pts, heights, contact, viol, lam, stat, sol.iterations + iters, tol, True)


def _solve_pose_torch(t, res, cen, Pn, robot, xs, ys, yaws, tol, max_iters, rho, dtype, chunk) -> PoseSolution:
    """:func:`solve_pose` through the batched torch code."""
    B, M = len(xs), t.shape[0]
    grid = PreparedGrid(t, res, cen, dtype)
    prob = _Problem(grid, Pn, np.asarray(robot.masses, np.float64), xs, ys, yaws, M > 1, dtype)
    prob.rho = float(rho)
    C = int(chunk)

    # ---------------------------------------------------------------- start: plane fit, no penetration
    q_all = torch.zeros((B, 3), dtype=dtype)
    bad: list[int] = []
    for a in range(0, B, C):
        ids = torch.arange(a, min(a + C, B))
        q0 = torch.zeros((len(ids), 3), dtype=dtype)
        r0 = prob.rows(ids, q0)
        h0 = prob.heights(ids, r0, keep_nan=True)
        fin = torch.isfinite(h0)
        none = ~fin.any(1)
        if bool(none.any()):
            bad += (ids[none]).tolist()
            continue
        PT = prob.PT if prob.shared_points else prob.PT.index_select(0, ids)
        px, py = PT[:, 0].expand(len(ids), -1), PT[:, 1].expand(len(ids), -1)
        roll, pitch = _plane_attitude(h0, fin, px, py)
        q1 = torch.cat([torch.zeros_like(roll), roll, pitch], 1)
        r1 = prob.rows(ids, q1)
        h1 = prob.heights(ids, r1, keep_nan=True)
        zp = r1[:, 2]
        gap = torch.where(torch.isfinite(h1), h1 - zp, torch.full_like(h1, -float("inf"))).amax(1)
        gap0 = torch.where(fin, h0, torch.full_like(h0, -float("inf"))).amax(1) - zp.amin(1)
        prob.K[ids, 4] = torch.where(torch.isfinite(gap), gap, gap0)  # zref: heights are handled relative to it
        q_all[ids] = q1
    if bad:
        raise _no_known_cell(bad, xs, ys)

    # ---------------------------------------------------------------- iterations on a working pool
    n_iter = torch.zeros(B, dtype=torch.long)
    wid = torch.arange(0, min(C, B))
    queue = len(wid)
    q = q_all[wid].clone()
    cnt = torch.zeros(len(wid), dtype=torch.long)
    consts = _IterConsts(prob, tol, rho, dtype)
    max_it = int(max_iters)
    while len(wid):
        K = prob.K.index_select(0, wid)
        step, done = _iteration(prob, consts, wid, q, K)
        q = q + step  # done rows get a zero step
        cnt += 1
        retire = done | (cnt >= max_it)
        if bool(retire.any()):
            gone = torch.nonzero(retire)[:, 0]
            q_all[wid[gone]] = q[gone]
            n_iter[wid[gone]] = cnt[gone]
            keep = torch.nonzero(~retire)[:, 0]
            wid, q, cnt = wid[keep], q[keep], cnt[keep]
            n_new = min(C - len(wid), B - queue)
            if n_new > 0:  # refill the pool: the batch stays full (and cache-sized) until the queue is empty
                new = torch.arange(queue, queue + n_new)
                queue += n_new
                wid = torch.cat([wid, new])
                q = torch.cat([q, q_all[new]])
                cnt = torch.cat([cnt, torch.zeros(n_new, dtype=torch.long)])

    # ---------------------------------------------------------------- final evaluation
    max_violation, contact, heights_out, pts, lam, stat = _final(prob, robot, q_all, xs, ys, yaws, tol, C)
    # the returned pose itself: feasible within tol and a KKT point (eq. 1, 5) over its contacts
    z_abs = (prob.K[:, 4].double() + q_all[:, 0].double()).numpy()
    return _solution(xs, ys, yaws, z_abs, q_all[:, 1].double().numpy(), q_all[:, 2].double().numpy(), pts, heights_out, contact,
                     max_violation, lam, stat, int(n_iter.max()) if B else 0, tol)


def _no_known_cell(bad: list[int], xs: np.ndarray, ys: np.ndarray) -> ValueError:
    """The error for poses with no known cell under the robot (the first five named)."""
    bad = bad[:5]
    return ValueError(
        "heights: expected at least one known cell under the robot, found none (all NaN or outside the map) "
        f"for poses {bad} (x={xs[bad].round(3).tolist()}, y={ys[bad].round(3).tolist()})"
    )


def _solve_pose_kernels(t, res, cen, Pn, robot, xs, ys, yaws, tol, max_iters, rho, threads) -> PoseSolution:
    """:func:`solve_pose` through the compiled kernels (same algorithm as the torch path)."""
    M, H, W = t.shape
    B = len(xs)
    vdt = np.float64 if t.dtype == torch.float64 else np.float32
    val, coef, allknown = _kernels.padded_grids(t.detach().cpu().numpy().astype(vdt, copy=False))
    c = cen.numpy().astype(np.float64)
    if M > 1 and c.shape[0] == 1:
        c = np.repeat(c, M, 0)
    cx, cy = (c[:, 0], c[:, 1]) if M > 1 else (c[0, 0], c[0, 1])
    K = np.empty((B, 5))
    K[:, 0:2] = world_to_uv_np(np.stack([xs, ys], -1), (H, W), res, (cx, cy))  # continuous cell indices of base_link
    K[:, 2] = np.cos(yaws) / res
    K[:, 3] = np.sin(yaws) / res
    K[:, 4] = 0.0
    P = np.ascontiguousarray(Pn, np.float64)
    masses = np.asarray(robot.masses, np.float64)
    w = masses / masses.sum()
    q = np.empty((B, 3))
    iters = np.zeros(B, np.int64)
    bad = np.zeros(B, np.bool_)
    parts = _kernels.batch_ranges(B, threads)
    per_map = M > 1
    per_pts = P.shape[0] > 1
    step_max = np.array([0.2, 0.1, 0.1])

    def solve(a, b):
        return _kernels.pose_kernel(
            coef[a:b] if per_map and allknown else coef,
            val[a:b] if per_map else val,
            allknown,
            H,
            W,
            P[a:b] if per_pts else P,
            w,
            K[a:b],
            q[a:b],
            iters[a:b],
            bad[a:b],
            tol,
            max_iters,
            rho,
            step_max,
            DELTA * tol,
        )

    if sum(_kernels.run_parts(solve, parts)):
        raise _no_known_cell(np.flatnonzero(bad).tolist(), xs, ys)
    N = P.shape[1]
    max_violation = np.empty(B)
    contact = np.empty((B, N), np.bool_)
    heights = np.empty((B, N))
    pts = np.empty((B, N, 3))
    lam = np.empty((B, N))
    stat = np.empty(B)
    mg = masses * GRAVITY
    cyaw, syaw = np.cos(yaws), np.sin(yaws)

    def final(a, b):
        _kernels.pose_final_kernel(
            coef[a:b] if per_map and allknown else coef,
            val[a:b] if per_map else val,
            allknown,
            H,
            W,
            P[a:b] if per_pts else P,
            mg,
            K[a:b],
            q[a:b],
            tol,
            xs[a:b],
            ys[a:b],
            cyaw[a:b],
            syaw[a:b],
            max_violation[a:b],
            contact[a:b],
            heights[a:b],
            pts[a:b],
            lam[a:b],
            stat[a:b],
            12,
            50,
        )

    _kernels.run_parts(final, parts)
    return _solution(xs, ys, yaws, K[:, 4] + q[:, 0], q[:, 1].copy(), q[:, 2].copy(), pts, heights, contact, max_violation, lam, stat,
                     int(iters.max()) if B else 0, tol)


class _IterConsts:
    """Constants of one iteration (allocated once per solve)."""

    def __init__(self, prob: _Problem, tol: float, rho: float, dtype):
        self.rho = float(rho)
        self.eps = self.rho * 1e-4
        self.delta = DELTA * tol
        self.tol = float(tol)
        self.step_max = torch.tensor([0.2, 0.1, 0.1], dtype=dtype)
        self.step_tol = 0.1 * tol  # rad and m: the pose is within ~step_tol of its fixed point
        self.eye6 = torch.tensor(_EYE6, dtype=dtype) * self.eps
        self.w = prob.w[None, :]  # (1, N)


def _iteration(prob: _Problem, k: _IterConsts, ids, q, K):
    """One projected Gauss-Newton + Armijo iteration for the working rows; ``(step (b, 3), done (b,))``.

    Float 0/1 indicators instead of boolean masks (boolean tensor ops are slow on CPU).
    """
    rho, delta = k.rho, k.delta
    b = q.shape[0]
    # 1. re-establish the point-cell correspondences at the current pose (heights frozen below)
    rows = prob.rows(ids, q, K)
    h = prob.heights(ids, rows)
    zi = rows[:, 2]
    c = h - zi  # > 0: penetration
    cpos = c.clamp_min(0.0)
    Qt = rows[:, 3:9].transpose(1, 2)  # (b, N, 6): 1, a_r, a_p, a_r^2, a_r a_p, a_p^2
    A = rows[:, 3:6]
    # touching band: points within delta of the terrain are treated as touching it
    m = torch.add(c, delta).sign_().clamp_min_(0.0)
    # 2. Gauss-Newton step on the merit (one bmm gives the gradient, the normal matrix and its rhs)
    Wt = torch.empty((b, 3, prob.N), dtype=q.dtype)
    torch.add(k.w, cpos, alpha=-rho, out=Wt[:, 0])  # merit gradient weights r_i = w_i - rho max(0, c_i)
    torch.mul(m, rho, out=Wt[:, 1])
    torch.addcmul(k.w.expand(b, -1), c, m, value=-rho, out=Wt[:, 2])  # model gradient w_i - rho c_i m_i
    R = torch.bmm(Wt, Qt)  # (b, 3, 6)
    g = R[:, 0, :3]
    J = (R[:, 1] + k.eye6).index_select(1, _SYM_T).view(b, 3, 3)
    step = -torch.linalg.solve(J, R[:, 2, :3]).contiguous()
    dz = torch.bmm(step[:, None, :], A)[:, 0]  # linearised vertical motion of each point
    # second active-set pass: drop the touching points the local model would pull down
    pull = torch.sub(dz, c).sign_().clamp_min_(0.0).mul_(m)
    npull = pull.sum(1)
    if bool((npull > 0).any()):
        pr = torch.nonzero(npull)[:, 0]
        m2 = m[pr] - pull[pr]
        cr_ = c[pr]
        W2 = torch.empty((len(pr), 2, prob.N), dtype=q.dtype)
        torch.mul(m2, rho, out=W2[:, 0])
        torch.addcmul(k.w.expand(len(pr), -1), cr_, m2, value=-rho, out=W2[:, 1])
        R2 = torch.bmm(W2, Qt[pr])
        J2 = (R2[:, 0] + k.eye6).index_select(1, _SYM_T).view(-1, 3, 3)
        s2 = -torch.linalg.solve(J2, R2[:, 1, :3]).contiguous()
        step = step.clone()
        step[pr] = s2
        dz = dz.clone()
        dz[pr] = torch.bmm(s2[:, None, :], A[pr])[:, 0]
    newton = step.abs().amax(1)
    scale = 1.0 / (step.abs() / k.step_max).amax(1, keepdim=True).clamp_min(1.0)  # keeps the direction
    step = step * scale
    # 3. projection: stop at the first free point that would reach the terrain
    # (t_i = (c_i - delta) / dz_i for free points moving down; land it delta deep, so that it is in the
    # touching model of the next iteration); touching points and upward motion give huge ratios
    num = torch.add(c, m, alpha=-1e6).sub_(delta)
    den = dz.mul(scale).clamp_max_(-1e-12)
    t_hit = (num / den).amin(1).clamp(0.0, 1.0)
    step = step * t_hit[:, None]
    # 4. Armijo on the merit (heights frozen): full step for all rows, backtracking for the rejected few
    phi0 = _merit_lin(prob, ids, q, K) + 0.5 * rho * (cpos * cpos).sum(1)
    slope = (g * step).sum(1)
    uphill = slope > 0  # the touching-model step is not a descent direction: steepest descent
    if bool(uphill.any()):
        sd = -g / (rho * (m.sum(1, keepdim=True) + 1.0))
        sd = sd / (sd.abs() / k.step_max).amax(1, keepdim=True).clamp_min(1.0)
        step = torch.where(uphill[:, None], sd, step)
        slope = torch.where(uphill, (g * sd).sum(1), slope)
    qt = q + step
    ct = (h - _z_rows(prob, ids, qt, K)).clamp_min_(0.0)
    phit = _merit_lin(prob, ids, qt, K) + 0.5 * rho * (ct * ct).sum(1)
    ok = phit <= phi0 + 1e-4 * slope + 1e-7 * (1.0 + phi0.abs())
    if not bool(ok.all()):
        rj = torch.nonzero(~ok)[:, 0]
        ts = _armijo_backtrack(prob, ids[rj], h[rj], q[rj], step[rj], phi0[rj], slope[rj], phit[rj], K[rj])
        step = step.clone()
        step[rj] = step[rj] * ts[:, None]
    viol = c.amax(1)
    done = (viol <= k.tol) & (newton <= k.step_tol)
    step = step * (~done)[:, None].to(step.dtype)
    return step, done


def _final(prob: _Problem, robot, q_all, xs, ys, yaws, tol, C):
    """Heights, violation, contacts, world points and contact forces at the solved poses (chunked)."""
    B, N = prob.B, prob.N
    max_violation = np.empty(B)
    contact = np.empty((B, N), bool)
    heights = np.empty((B, N))
    pts = np.empty((B, N, 3))
    lam = np.empty((B, N))
    stat = np.empty(B)
    Pd = torch.as_tensor(np.swapaxes(prob.PT.double().numpy(), 1, 2))  # (1 or B, N, 3)
    mg = torch.as_tensor(np.asarray(robot.masses, np.float64) * GRAVITY)
    for a in range(0, B, C):
        ids = torch.arange(a, min(a + C, B))
        q = q_all[ids]
        rows = prob.rows(ids, q)
        h = prob.heights(ids, rows, keep_nan=True)
        c = h - rows[:, 2]
        cd = c.double()
        sl = slice(a, a + len(ids))
        max_violation[sl] = cd.nan_to_num(nan=-float("inf")).amax(1).numpy()
        contact[sl] = (torch.isfinite(c) & (c >= -tol)).numpy()
        heights[sl] = h.double().numpy()
        # world points in float64
        qd = q.double()
        z_abs = prob.K[ids, 4].double() + qd[:, 0]
        R = rpy_to_matrix_torch(qd[:, 1], qd[:, 2], torch.as_tensor(yaws[sl]))
        P = Pd if Pd.shape[0] == 1 else Pd[ids]
        W = torch.einsum("bij,bnj->bni", R, P.expand(len(ids), -1, -1))
        W[..., 0] += torch.as_tensor(xs[sl])[:, None]
        W[..., 1] += torch.as_tensor(ys[sl])[:, None]
        W[..., 2] += z_abs[:, None]
        pts[sl] = W.numpy()
        # contact forces: the KKT inner problem (eq. 4) at the solution, solved exactly, over the
        # contact points (within tol of the terrain). Over all points, its 1 / d_i^2 regulariser would
        # spread the tiny stationarity residual of a converged pose onto points centimetres above the
        # terrain (~1 N each, up to ~10% of the weight in total on rough ground).
        touch = torch.isfinite(cd) & (cd >= -tol)
        D = torch.where(touch, (cd * cd).clamp_min(1e-12), torch.full_like(cd, float("inf")))
        Ad = rows[:, 3:6].double()
        bm = torch.bmm(mg[None, None, :].expand(len(ids), 1, -1), Ad.transpose(1, 2))[:, 0]
        lam_k, resid, _ = nnls_dual(Ad, bm, D, Q=rows[:, 3:9].double())
        lam[sl] = lam_k.numpy()
        stat[sl] = (resid.norm(dim=1) / bm.norm(dim=1)).numpy()
    return max_violation, contact, heights, pts, lam, stat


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
