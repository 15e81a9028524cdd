"""Batched exact NNLS through its three-unknown dual (shared by the KKT-loss and the pose solver).

``min_{lambda >= 0} |b - A lambda|^2 + sum_i D_i lambda_i^2`` with ``A: (B, 3, N)``: see
:mod:`terrainstudio.physics.kkt` for the derivation.

Implementation notes (performance): every per-point quantity is one batched op on ``(b, N)``
(``a_i . y`` for all points is one ``bmm``, the six entries of the Newton matrix
``I + sum_active a_i a_i^T / D_i`` another, from precomputed per-point products); active sets are
float 0/1 indicators (boolean tensor ops are several times slower on CPU); plain Newton steps first,
the Armijo-globalised version only for the samples whose active sets cycle. Device-agnostic:
every tensor is made on the inputs' device (the KKT-loss's torch reference runs it on a GPU).
"""

from __future__ import annotations

import torch

__all__ = ["nnls_dual", "GRAVITY"]

GRAVITY = 9.81


# J (3 x 3, symmetric) from its six entries [J00, J01, J02, J11, J12, J22]
_SYM_T = torch.tensor([0, 1, 2, 1, 3, 4, 2, 4, 5])


def _rowdot(s: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``(b,)`` row-wise dot products of ``(b, N)`` tensors (one op)."""
    return torch.bmm(s[:, None, :], t[:, :, None])[:, 0, 0]


def nnls_dual(
    A: torch.Tensor, b: torch.Tensor, D: torch.Tensor, max_iters: int = 50, newton_iters: int = 12, Q: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Batched exact solution of ``min_{lambda >= 0} |b - A lambda|^2 + sum_i D_i lambda_i^2``.

    Semismooth Newton on the three-unknown dual (see the module docstring); ``D_i = inf`` removes
    point ``i`` (``lambda_i = 0``). A sample is done (and then exact) when the Newton point of its
    current active set has that same active set. Phase 1: up to ``newton_iters`` full Newton
    steps (a handful of batched ops each; finished samples leave the working set once they are
    half of it); phase 2, only for samples still not done (cycling active sets, rare): Newton with
    Armijo backtracking on the dual objective, globally convergent.

    Args:
        A: ``(B, 3, N)``; b: ``(B, 3)``; D: ``(B, N)`` > 0 (float64 recommended).
        Q: optional precomputed ``(B, 6, N)`` per-point products
            ``[a0 a0, a0 a1, a0 a2, a1 a1, a1 a2, a2 a2]`` (rows of ``A``: ``a0, a1, a2``).

    Returns:
        ``(lambda (B, N), y = b - A lambda (B, 3), iterations)``.
    """
    if A.stride(-1) != 1:
        A = A.contiguous()
    invD = 1.0 / D  # 0 for removed points
    Bn, _, N = A.shape
    dt, dev = b.dtype, b.device
    sym = _SYM_T.to(dev)
    # per-point products for the Newton matrix J = I + sum_active a_i a_i^T / D_i: its six entries
    # are one bmm per step; active sets as float 0/1 indicators (boolean tensors are slow on CPU)
    if Q is None:
        a0, a1, a2 = A[:, 0], A[:, 1], A[:, 2]
        Q = torch.stack([a0 * a0, a0 * a1, a0 * a2, a1 * a1, a1 * a2, a2 * a2], 1)
    eye6 = torch.tensor([1.0, 0.0, 0.0, 1.0, 0.0, 1.0], dtype=dt, device=dev)
    y = b.clone()
    ind = torch.bmm(b[:, None, :], A)[:, 0].sign_().clamp_min_(0.0)  # active set at y = b
    work = None  # indices of the working samples (None: all)
    Aw, Qw, iDw, bw, yw = A, Q, invD, b, y
    done = torch.zeros((Bn, 1), dtype=dt, device=dev)  # 1 = exact, frozen
    n_done = 0
    it = 0
    for it in range(1, int(newton_iters) + 1):
        # on the current piece F(y) = J y - b, so the Newton point is J^-1 b: computed directly
        # (not as y - J^-1 F, which would cancel |b|-sized numbers when D is tiny)
        j6 = torch.bmm((ind * iDw)[:, None, :], Qw.transpose(1, 2))[:, 0] + eye6
        target = torch.linalg.solve(j6.index_select(1, sym).view(-1, 3, 3), bw).contiguous()
        ind_new = torch.bmm(target[:, None, :], Aw)[:, 0].sign_().clamp_min_(0.0)
        same = ((ind_new - ind).abs_().sum(1, keepdim=True) == 0).to(dt)
        yw = torch.lerp(target, yw, done)  # frozen samples keep their solution
        done = torch.maximum(done, same)
        k = int(done.sum())
        if k == len(done):
            break
        ind = ind_new
        if 2 * k >= len(done) and k > n_done:  # compact: the finished samples leave
            keep = torch.nonzero(done[:, 0] == 0)[:, 0]
            fin = torch.nonzero(done[:, 0])[:, 0]
            y[fin if work is None else work[fin]] = yw[fin]
            work = keep if work is None else work[keep]
            Aw, Qw, iDw, bw, yw, ind = Aw[keep], Qw[keep], iDw[keep], bw[keep], yw[keep], ind[keep]
            done = done[keep]
            k = 0
        n_done = k
    if work is None:
        y = yw
    else:
        y[work] = yw
    if not bool(done.all()):
        rest = torch.nonzero(done[:, 0] == 0)[:, 0]
        if work is not None:
            rest = work[rest]
        y = y.clone()
        y[rest], it2 = _nnls_dual_armijo(A[rest], b[rest], invD[rest], y[rest], max_iters)
        it += it2
    s = torch.bmm(y[:, None, :], A)[:, 0]
    lam = s.clamp_min(0.0) * invD
    return lam, y, it


def _nnls_dual_armijo(A: torch.Tensor, b: torch.Tensor, invD: torch.Tensor, y0: torch.Tensor, max_iters: int) -> tuple[torch.Tensor, int]:
    """Globalised semismooth Newton (Armijo on the dual objective) from ``y0``; ``(y, iterations)``."""
    B = b.shape[0]
    dt, dev = b.dtype, b.device
    eye = torch.eye(3, dtype=dt, device=dev)
    y = y0.clone()
    work = torch.arange(B, device=dev)
    yw, bw, Aw, iDw = y0, b, A, invD
    sw = torch.bmm(yw[:, None, :], Aw)[:, 0]
    it = 0
    for it in range(1, max_iters + 1):
        act = sw > 0
        wgt = iDw * act
        u = sw * wgt  # lambda(y) on the current piece
        J = torch.baddbmm(eye, Aw * wgt[:, None, :], Aw.transpose(1, 2))
        target = torch.linalg.solve(J, bw).contiguous()
        step = target - yw
        Au = torch.bmm(Aw, u[:, :, None])[:, :, 0]
        F = yw + Au - bw  # dual gradient
        slope = (F * step).sum(1)
        psi0 = 0.5 * (yw * yw).sum(1) + 0.5 * _rowdot(u, sw) - (bw * yw).sum(1)
        tol = 1e-14 * (1.0 + psi0.abs())
        t = torch.ones(len(yw), dtype=dt, device=dev)
        acc = torch.zeros(len(yw), dtype=torch.bool, device=dev)
        dsw = torch.bmm(step[:, None, :], Aw)[:, 0]
        for _ in range(30):
            yt = yw + t[:, None] * step
            rt = (sw + t[:, None] * dsw).clamp_min(0.0)
            pt = 0.5 * (yt * yt).sum(1) + 0.5 * _rowdot(rt, rt * iDw) - (bw * yt).sum(1)
            acc |= pt <= psi0 + 1e-4 * t * slope + tol
            if bool(acc.all()):
                break
            t = torch.where(acc, t, 0.5 * t)
        tt = torch.where(acc, t, torch.zeros_like(t))
        full = acc & (t == 1.0)
        yw = torch.where(full[:, None], target, yw + tt[:, None] * step)
        snew = torch.bmm(yw[:, None, :], Aw)[:, 0]
        # exact once the full Newton step keeps the active set it was computed on
        done = full & ((snew > 0) == act).all(1)
        if bool(done.any()):
            y[work[done]] = yw[done]
            keep = ~done
            if not bool(keep.any()):
                work = work[:0]
                break
            work = work[keep]
            yw, bw, Aw, iDw, sw = yw[keep], bw[keep], Aw[keep], iDw[keep], snew[keep]
        else:
            sw = snew
    if len(work):
        y[work] = yw
    return y, it
