"""KKT-loss (doc 000 eq. 3, 4, Alg. 1): batched, exact inner NNLS, differentiable w.r.t. heights.

For a pose ``phi = (alpha, t)`` and heights ``h``, with the robot's points ``z_i = [R(alpha) p_i + t]_z``,
``d_i = h(x_i, y_i) - z_i`` (bilinear look-up) and ``a_i = d z_i / d(t_z, roll, pitch)`` (the only
non-zero rows of ``d z_i / d(alpha, t)``: ``t_x``, ``t_y`` and yaw do not move ``z_i``),

    L(phi, h) = min_{lambda >= 0} || b - A lambda ||^2 + sum_i (lambda_i d_i)^2   (eq. 4)
                + C sum_i max(0, d_i)^2,                                        (eq. 3)

with ``A = [a_1 ... a_N]`` (3 x N) and ``b = A m g`` (the stationarity residual
``sum_i (m_i g - lambda_i) a_i`` lives in R^3: z-force, roll-torque, pitch-torque).

**Inner problem, exactly.** It is a strictly convex NNLS in N unknowns whose dual has only three:
with ``D_i = d_i^2``,

    lambda_i(y) = max(0, a_i . y) / D_i,    y* = argmin_y  1/2 |y|^2 + 1/2 sum_i max(0, a_i . y)^2 / D_i - b . y,

and ``y* = b - A lambda*`` is the stationarity residual itself. The dual is a smooth, strictly convex,
piecewise-quadratic function of ``y in R^3``; it is minimised for the whole batch at once by
semismooth Newton steps (3 x 3 systems ``I + sum_{active} a_i a_i^T / D_i``, batched LU). On a
piecewise quadratic the Newton point is exact once the active set ``{i : a_i . y > 0}`` is right, so
a sample is done when the Newton point of its active set has that same active set (typically 4-8
steps; plain Newton steps for the whole batch first, Armijo backtracking only for the rare samples
whose active sets cycle). No per-sample Python loop, no scipy. Points exactly on the terrain (``d_i = 0``) make
``lambda_i`` unbounded by the regulariser; ``D_i`` is floored at ``d_floor^2`` (1e-6 m), which
changes the optimum by at most ``sum lambda_i^2 d_floor^2`` (~1e-8 N^2 here). Points over unknown
cells (NaN) are unconstrained: ``lambda_i = 0`` and no feasibility term.

**Gradients (Alg. 1).** ``lambda*`` is detached and substituted into eq. 3. This is exact, not an
approximation: the inner minimiser is unique (strict convexity) and the feasible set
``lambda >= 0`` does not depend on ``h``, so by Danskin's (envelope) theorem the derivative of the
min-value equals the partial derivative at fixed ``lambda*``. Hence, w.r.t. the heights,

* ``complementarity = sum (lambda*_i d_i)^2`` carries gradient (through ``d_i``);
* ``feasibility = C sum max(0, d_i)^2`` carries gradient (through ``d_i``);
* ``stationarity = |b - A lambda*|^2`` carries **no** gradient w.r.t. the heights: at fixed
  ``lambda*`` it depends on the pose and the robot only (its dependence on ``h`` through
  ``lambda*`` is cancelled by the envelope theorem) — the reason the reference code detaches it.

W.r.t. the poses (if they require grad) all three terms carry gradient (``A``, ``b``, ``z_i`` and the
look-up positions move with the pose), again exact by the same argument.

**Two code paths, same values.** Poses without gradient (the training case: ground-truth poses)
on the CPU take the compiled kernels (:mod:`._kernels`: one pass per sample, the heights' gradient
scattered by a compiled backward, dense or with ``sparse_grad=True`` as a sparse COO tensor).
Everything else takes the **torch reference**: plain autograd through the look-up
(:func:`terrainstudio.core.sampling.sample_bilinear`) and the system, the inner NNLS solved
exactly in float64 on the tensors' own device. It is device-agnostic (CUDA tensors stay on the
GPU: no host copies on its path; tested under a device guard), returns tensors, and is what
``backend="torch"``, GPU tensors and poses that require grad get (tested equal to the kernels).

Example:
    >>> import torch
    >>> from terrainstudio.robots import load_robot
    >>> robot = load_robot("kkt_reference")
    >>> h = torch.zeros(1, 32, 32, requires_grad=True)
    >>> poses = torch.tensor([[0.0, 0.0, 0.1, 0.0, 0.0, 0.0]])  # tracks exactly on the ground
    >>> res = kkt_loss(h, poses, robot)
    >>> bool(res.loss[0] < 1e-6 * res.b_norm2[0])
    True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from terrainstudio.core import rpy_to_matrix_torch
from terrainstudio.core.sampling import sample_bilinear, world_to_uv

from . import _buffers, _kernels
from ._checks import body_points, check_poses, check_robot
from ._kernels import use_kernels
from ._nnls import GRAVITY, nnls_dual

__all__ = ["KKTResult", "kkt_loss", "nnls_dual", "sample_heights", "kkt_system"]

D_FLOOR = 1e-6  # m: |d_i| below this counts as "on the terrain" in the inner problem


@dataclass
class KKTResult:
    """Result of :func:`kkt_loss` (tensors, batch first).

    Attributes:
        loss: ``(B,)`` stationarity + complementarity + feasibility (differentiable).
        multipliers: ``(B, N)`` the inner NNLS solution ``lambda*`` (N; detached).
        stationarity: ``(B,)`` ``|b - A lambda*|^2`` (no gradient w.r.t. heights, see module doc).
        complementarity: ``(B,)`` ``sum (lambda*_i d_i)^2``.
        feasibility: ``(B,)`` ``C sum max(0, d_i)^2``.
        d: ``(B, N)`` ``h_i - z_i`` (NaN where unknown).
        b_norm2: ``(B,)`` ``|b|^2`` (the scale of the loss: the loss of the robot floating freely).
        newton_iterations: dual Newton steps used.
    """

    loss: torch.Tensor
    multipliers: torch.Tensor
    stationarity: torch.Tensor
    complementarity: torch.Tensor
    feasibility: torch.Tensor
    d: torch.Tensor
    b_norm2: torch.Tensor
    newton_iterations: int


def sample_heights(heights: torch.Tensor, x: torch.Tensor, y: torch.Tensor, resolution: float, center: torch.Tensor) -> torch.Tensor:
    """Differentiable NaN-aware bilinear look-up at world points (gathers only the needed cells).

    :func:`terrainstudio.core.sampling.world_to_uv` and ``sample_bilinear`` (the one torch rule):
    unknown corners left out, the known weights renormalised; NaN outside the map or where all
    four corners are unknown. Any device.

    Args:
        heights: ``(M, H, W)``, M = 1 or B.
        x, y: ``(B, N)`` world coordinates in the grid frame.
        resolution: cell size (m).
        center: ``(M, 2)`` or ``(1, 2)`` map centres.

    Returns:
        ``(B, N)`` heights, differentiable w.r.t. ``heights``, ``x`` and ``y``.
    """
    uv = world_to_uv(torch.stack([x, y], -1), resolution, tuple(heights.shape[1:]), center.to(x.dtype)[:, None, :])
    return sample_bilinear(heights, uv)


def kkt_system(P: torch.Tensor, masses: torch.Tensor, poses: torch.Tensor):
    """Posed points and the stationarity system of eq. 3 (differentiable w.r.t. the poses).

    Args:
        P: ``(1 or B, N, 3)`` body-frame points.
        masses: ``(N,)`` kg.
        poses: ``(B, 6)`` ``[x, y, z, roll, pitch, yaw]``.

    Returns:
        ``(xw, yw, zw, A, b)``: world coordinates ``(B, N)`` each, ``A: (B, 3, N)`` rows
        ``d z_i / d(t_z, roll, pitch)``, ``b = A m g: (B, 3)``.
    """
    roll, pitch, yaw = poses[:, 3], poses[:, 4], poses[:, 5]
    R = rpy_to_matrix_torch(roll, pitch, yaw)  # (B, 3, 3)
    W = torch.einsum("bij,bnj->bni", R, P.expand(poses.shape[0], -1, -1)) + poses[:, None, :3]
    px, py, pz = P[..., 0], P[..., 1], P[..., 2]
    cr, sr = roll.cos()[:, None], roll.sin()[:, None]
    cp, sp = pitch.cos()[:, None], pitch.sin()[:, None]
    a_roll = cp * (cr * py - sr * pz)
    a_pitch = -cp * px - sp * (sr * py + cr * pz)
    A = torch.stack([torch.ones_like(a_roll.expand_as(a_pitch)), a_roll.expand_as(a_pitch), a_pitch], 1)
    b = torch.einsum("bkn,n->bk", A, masses * GRAVITY)
    return W[..., 0], W[..., 1], W[..., 2], A, b


def kkt_loss(
    heights,
    poses,
    robot,
    resolution: float = 0.1,
    center=(0.0, 0.0),
    C: float = 100.0,
    joint_angles=None,
    backend: str = "auto",
    sparse_grad: bool = False,
    threads: int | None = None,
) -> KKTResult:
    """KKT-loss of heights for ground-truth poses (doc 000 eq. 3, 4, Alg. 1), batched.

    Args:
        heights: ``(B, H, W)`` tensor (or ``(1, H, W)`` shared by all poses); float32 or float64;
            NaN = unknown; on any device (CPU tensors can take the compiled kernels, others the
            torch reference on their own device). Gradients flow to it (and to any network that
            produced it).
        poses: ``(B, 6)`` ``[x, y, z, roll, pitch, yaw]`` in the grid frame (for robot-centric maps:
            x = y = yaw = 0 and z relative to base_link). May require grad.
        robot: a :class:`~terrainstudio.robots.RobotModel` (its default configuration unless
            ``joint_angles``: a mode, ``(J,)`` or ``(B, J)``).
        resolution: cell size (m); center: ``(2,)`` or ``(B, 2)`` map centre(s).
        C: weight of the primal-feasibility term (doc 000 uses 100).
        backend: ``"auto"`` (compiled CPU kernels for CPU tensors when numba is available, the
            torch reference otherwise, e.g. for CUDA tensors), ``"kernels"`` (CPU tensors only) or
            ``"torch"``; same values either way (poses that require grad always take the torch
            reference).
        sparse_grad: give the heights a sparse COO gradient (at most 4N entries per sample, like
            ``torch.nn.Embedding(sparse=True)``) instead of a dense ``(B, H, W)`` one. For a leaf
            heights tensor (a map optimised directly) or sparse-aware optimisers (``torch.optim.SGD``,
            ``SparseAdam``); a network's backward needs the dense default. CPU kernels only.
            Results are tensors on the heights' device.
        threads: the kernels' threads (samples split into contiguous parts); ``None`` follows
            ``torch.get_num_threads()``. Results do not depend on it.

    Returns:
        a :class:`KKTResult`. Which terms carry gradient and why: see the module docstring
        (stationarity has none w.r.t. heights; complementarity and feasibility do; all exact by
        Danskin's theorem with the detached inner minimiser).

    Raises:
        ValueError: wrong shapes, NaN / inf poses, an empty robot, a non-positive C, a sample
            with no known cell under the robot, poses on another device than the heights, or
            ``backend="kernels"`` for tensors that are not on the CPU.
    """
    robot = check_robot(robot)
    if not isinstance(heights, torch.Tensor):
        heights = torch.as_tensor(np.asarray(heights))
    if heights.dim() != 3 or not heights.dtype.is_floating_point or heights.shape[1] < 2 or heights.shape[2] < 2:
        raise ValueError(f"heights: expected a floating (B, H, W) tensor with H, W >= 2, found {tuple(heights.shape)} {heights.dtype}")
    dtype, dev = heights.dtype, heights.device
    on_cpu = dev.type == "cpu"
    if backend == "kernels" and not on_cpu:
        raise ValueError(
            f"heights: expected a CPU tensor for backend='kernels', found one on {dev} (the compiled kernels run on the CPU: "
            "pass heights.cpu(), gradients flow back through the copy, or use backend='auto' / 'torch', which runs on any device)"
        )
    if isinstance(poses, torch.Tensor) and poses.device != dev:
        raise ValueError(f"poses: expected a tensor on the heights' device {dev}, found one on {poses.device}")
    poses = check_poses(poses, None)
    B = poses.shape[0]
    if heights.shape[0] not in (1, B):
        raise ValueError(f"heights: expected a batch of 1 or {B} maps to match poses (B = {B}), found {heights.shape[0]}")
    if not (np.isfinite(C) and C > 0):
        raise ValueError(f"C: expected a positive number, found {C!r}")
    if threads is not None and int(threads) < 1:
        raise ValueError(f"threads: expected a positive number of threads or None, found {threads!r}")
    if not (np.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution: expected a positive number of metres, found {resolution!r}")
    cen = torch.as_tensor(np.asarray(center, np.float64) if not isinstance(center, torch.Tensor) else center, dtype=dtype, device=dev)
    if cen.shape == (2,):
        cen = cen[None]
    if cen.dim() != 2 or cen.shape[1] != 2 or cen.shape[0] not in (1, heights.shape[0]):
        raise ValueError(f"center: expected (2,) or ({heights.shape[0]}, 2), found {tuple(cen.shape)}")
    Pn = body_points(robot, joint_angles, B)
    pose_grad = poses.requires_grad and torch.is_grad_enabled()
    kernels = use_kernels(backend) and on_cpu and not pose_grad
    if sparse_grad and not kernels:
        why = f"backend={backend!r}" + (" and poses that require grad" if pose_grad else "") + ("" if on_cpu else f" and tensors on {dev}")
        raise ValueError(
            f"sparse_grad: expected False with {why}, found True (sparse gradients come from the CPU kernels, for poses without gradient)"
        )
    if kernels:
        return _kkt_loss_kernels(heights, poses.detach(), Pn, robot, resolution, cen, C, sparse_grad, threads)
    return _kkt_loss_torch(heights, poses.to(dev, dtype), torch.as_tensor(Pn, dtype=dtype, device=dev), robot, resolution, cen, C)


def _no_known_cell(known: torch.Tensor) -> None:
    none = ~known.any(1)
    if bool(none.any()):
        bad = torch.nonzero(none).flatten()[:5].tolist()
        raise ValueError(
            f"heights: expected at least one known cell under the robot, found none (all NaN or outside the map) for samples {bad}"
        )


class _KernelHeightTerms(torch.autograd.Function):
    """Complementarity and feasibility ``(B,)`` of the compiled forward, as functions of the heights.

    The forward kernel computed both terms and kept ``d_i``, ``lambda*_i`` and each point's four
    bilinear corners (first flat index, weights); backward scatters
    ``dL/dh_i = 2 d_i (gc lambda_i^2 + gf C [d_i > 0])`` onto them in one compiled pass, into a lazily zeroed dense buffer (only the touched pages are
    paid for) or, with ``sparse_grad``, into a sparse COO tensor. First-order only.
    """

    @staticmethod
    def forward(ctx, heights, comp, feas, saved, sparse):
        ctx.saved = saved
        ctx.sparse = sparse
        ctx.shape = heights.shape
        ctx.hdtype = heights.dtype
        return comp.clone(), feas.clone()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gc, gf):
        d, lam, base, wts, C = ctx.saved
        Bn = d.shape[0]
        gc = np.zeros(Bn) if gc is None else np.ascontiguousarray(gc.detach().double().cpu().numpy())
        gf = np.zeros(Bn) if gf is None else np.ascontiguousarray(gf.detach().double().cpu().numpy())
        M, H, W = ctx.shape
        args = (d, lam, base, wts, M, W, gc, gf, C)
        no_rows = np.empty((0, 0))
        if ctx.sparse:
            n = _kernels.kkt_backward_kernel(*args, no_rows, np.empty((3, 0), np.int64), np.empty(0))
            ind = np.empty((3, n), np.int64)  # exactly sized: contiguous, so autograd keeps it without a copy
            vals = np.empty(n)
            _kernels.kkt_backward_kernel(*args, no_rows, ind, vals)
            g = torch.sparse_coo_tensor(torch.from_numpy(ind), torch.from_numpy(vals).to(ctx.hdtype), (M, H, W), check_invariants=False)
            return g, None, None, None, None
        ndt = np.float64 if ctx.hdtype == torch.float64 else np.float32
        grad = _buffers.zeros((M, H * W), ndt)  # lazily zeroed pages, recycled when large
        # one thread: the scatter is cheap next to the first touch of the buffer's pages, and page
        # faults from several threads into one fresh mapping contend (5x slower here with 2)
        _kernels.kkt_backward_kernel(*args, grad, np.empty((3, 0), np.int64), np.empty(0))
        g = torch.from_numpy(grad).view(M, H, W)
        return (g if g.dtype == ctx.hdtype else g.to(ctx.hdtype)), None, None, None, None


def _kkt_loss_kernels(heights, poses, Pn, robot, resolution, cen, C, sparse_grad=False, threads=None) -> KKTResult:
    """Poses without gradient through the compiled kernels (same values as :func:`_kkt_loss_torch`)."""
    dtype = heights.dtype
    h = heights.detach()
    if h.dtype not in (torch.float32, torch.float64):
        h = h.float()
    h = h.contiguous().numpy()
    B = poses.shape[0]
    P = np.ascontiguousarray(Pn, np.float64)
    N = P.shape[1]
    p64 = poses.double().contiguous().numpy()
    c64 = cen.double().contiguous().numpy()
    d = np.empty((B, N))
    lam = np.empty((B, N))
    base = np.empty((B, N), np.int32 if h.shape[1] * h.shape[2] < 2**31 - 2**20 else np.int64)
    wts = np.empty((B, N, 4), h.dtype)  # float32 weights for float32 heights, float64 for float64
    out = np.zeros((B, 6))
    mg = np.asarray(robot.masses, np.float64) * GRAVITY
    parts = _kernels.batch_ranges(B, threads)
    per_map, per_pts, per_cen = h.shape[0] > 1, P.shape[0] > 1, c64.shape[0] > 1

    def forward(a, b):
        _kernels.kkt_forward_kernel(
            h[a:b] if per_map else h,
            P[a:b] if per_pts else P,
            mg,
            p64[a:b],
            float(resolution),
            c64[a:b] if per_cen else c64,
            float(C),
            D_FLOOR * D_FLOOR,
            12,
            50,
            d[a:b],
            lam[a:b],
            base[a:b],
            wts[a:b],
            out[a:b],
        )

    _kernels.run_parts(forward, parts)
    _no_known_cell(torch.from_numpy(out[:, 5:6] > 0))
    o = torch.from_numpy(out).to(dtype)
    stationarity, comp, feas, bn2 = o[:, 0], o[:, 1], o[:, 2], o[:, 3]
    if heights.requires_grad and torch.is_grad_enabled():
        saved = (d, lam, base, wts, float(C))
        comp, feas = _KernelHeightTerms.apply(heights, comp, feas, saved, bool(sparse_grad))
    return KKTResult(
        loss=stationarity + comp + feas,
        multipliers=torch.from_numpy(lam).to(dtype),
        stationarity=stationarity,
        complementarity=comp,
        feasibility=feas,
        d=torch.from_numpy(d).to(dtype),
        b_norm2=bn2,
        newton_iterations=int(out[:, 4].max()) if B else 0,
    )


def _kkt_loss_torch(heights, poses, P, robot, resolution, cen, C) -> KKTResult:
    """The torch reference: plain autograd through the look-up and the system (exact; any device).

    Every tensor lives on ``heights.device``; nothing on this path copies to the host.
    """
    dtype, dev = heights.dtype, heights.device
    m = torch.as_tensor(robot.masses, dtype=dtype, device=dev)
    xw, yw, zw, A, b = kkt_system(P, m, poses)
    h = sample_heights(heights, xw, yw, resolution, cen)
    known = torch.isfinite(h)
    _no_known_cell(known)
    d = h - zw  # (B, N), NaN where unknown
    d0 = torch.where(known, d, torch.zeros_like(d))

    # ---- inner NNLS (eq. 4), exact, float64, no gradient (Danskin)
    with torch.no_grad():
        dd = d0.detach().double()
        D = torch.where(known, (dd * dd).clamp_min(D_FLOOR * D_FLOOR), torch.full_like(dd, float("inf")))
        lam64, _, iters = nnls_dual(A.detach().double(), b.detach().double(), D)
    lam = lam64.to(dtype)

    resid = b - torch.einsum("bkn,bn->bk", A, lam)
    stationarity = (resid * resid).sum(1)
    complementarity = ((lam * d0) ** 2).sum(1)
    feasibility = C * (d0.clamp_min(0.0) ** 2).sum(1)
    loss = stationarity + complementarity + feasibility
    return KKTResult(
        loss=loss,
        multipliers=lam,
        stationarity=stationarity,
        complementarity=complementarity,
        feasibility=feasibility,
        d=d.detach(),
        b_norm2=(b.detach() ** 2).sum(1),
        newton_iterations=iters,
    )
