"""Compiled CPU kernels (numba) for the pose solver and the KKT-loss.

The torch implementations in :mod:`~terrainstudio.physics.pose` and :mod:`~terrainstudio.physics.kkt`
are batched, but on a CPU they are bound by the overhead and memory traffic of ~150 small tensor
ops per iteration over ``(B, N)`` arrays. These kernels run the *same algorithms* one pose
(or sample) at a time with every per-point quantity in registers: one pass over the points per
solver iteration, bilinear look-ups straight from the map, 3 x 3 systems in closed form, float64
throughout. They release the GIL (server threads keep running) and are compiled once per machine
(``cache=True``: the compiled code is kept next to this file, or in ``NUMBA_CACHE_DIR``).

Which path runs: ``backend="auto"`` (the default of :func:`~terrainstudio.physics.solve_pose` and
:func:`~terrainstudio.physics.kkt_loss`) takes these kernels for CPU tensors when numba imports,
and the torch code otherwise (``TERRAINSTUDIO_KERNELS=torch`` in the environment). Both run on
the CPU (the KKT-loss asks for ``heights.cpu()``; gradients flow back through the copy).
Both are tested to agree (``tests/test_physics_kernels.py``).

Look-up semantics are those of :func:`terrainstudio.core.sampling.sample_bilinear` and
:func:`terrainstudio.core.grid.sample_bilinear_np`: continuous cell indices
``u = (x - cx) / res + (H - 1) / 2`` (cell centres on integers), NaN outside
``[-0.5, H - 0.5] x [-0.5, W - 0.5]``, unknown (NaN) corners left out and the known weights
renormalised, NaN where no corner is known. :func:`_corners` is the one compiled copy of that
rule (the pose solver's packed coefficients of fully known grids are a faster form of the plain
bilinear case; ``tests/test_core_grid.py`` checks both against numpy, torch and a loop). The
warm-up that compiles these kernels ahead of use is :mod:`terrainstudio.physics.warmup`.
"""

from __future__ import annotations

import math
import os
import threading

import numpy as np

try:  # numba is a dependency; the torch path stays usable without it
    import numba as _nb

    _HAVE_NUMBA = True
except Exception:  # pragma: no cover - exercised only where numba is missing
    _nb = None
    _HAVE_NUMBA = False

__all__ = ["available", "use_kernels", "batch_ranges", "run_parts", "padded_grids", "pose_kernel", "pose_final_kernel", "kkt_forward_kernel", "kkt_backward_kernel"]


def available() -> bool:
    """The compiled kernels can run here (numba imports and they are not switched off)."""
    return _HAVE_NUMBA and os.environ.get("TERRAINSTUDIO_KERNELS", "auto").lower() != "torch"


_BACKENDS = ("auto", "kernels", "torch")


def use_kernels(backend: str) -> bool:
    """Whether a call with ``backend`` runs the compiled kernels (the callers' tensors are on the CPU).

    ``"auto"``: yes when :func:`available`; ``"kernels"``: yes (a ValueError without numba);
    ``"torch"``: no.
    """
    if backend not in _BACKENDS:
        raise ValueError(f"backend: expected one of {_BACKENDS}, found {backend!r}")
    if backend == "torch":
        return False
    if backend == "kernels":
        if not _HAVE_NUMBA:
            raise ValueError("backend: expected 'auto' or 'torch', found 'kernels' but numba is not installed")
        return True
    return available()


# no fast-math: NaN marks unknown cells, and LLVM's reassociation alone already folds the
# ``math.isfinite`` tests away (seen with numba 0.68)
_FASTMATH = False


_POOL = None
_POOL_LOCK = threading.Lock()


def batch_ranges(B: int, threads: int | None, min_per_thread: int = 32) -> list[tuple[int, int]]:
    """Split ``range(B)`` into contiguous parts, one per thread.

    ``threads=None`` follows torch's intra-op setting (``torch.get_num_threads()``); parts have at
    least ``min_per_thread`` poses (thread hand-off costs ~0.1 ms).
    """
    if threads is None:
        import torch

        threads = torch.get_num_threads()
    threads = int(threads)
    if threads < 1:
        raise ValueError(f"threads: expected a positive number of threads or None, found {threads}")
    n = max(1, min(threads, B // max(min_per_thread, 1)))
    edges = np.linspace(0, B, n + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]


def run_parts(fn, parts):
    """``[fn(a, b) for (a, b) in parts]``, the parts on worker threads (the kernels release the GIL)."""
    global _POOL
    if len(parts) == 1:
        return [fn(*parts[0])]
    from concurrent.futures import ThreadPoolExecutor

    with _POOL_LOCK:
        if _POOL is None or _POOL._max_workers < len(parts):
            _POOL = ThreadPoolExecutor(max_workers=max(len(parts), os.cpu_count() or 1), thread_name_prefix="ts-kernels")
        pool = _POOL
    futs = [pool.submit(fn, a, b) for a, b in parts[1:]]
    first = fn(*parts[0])  # the calling thread takes the first part
    return [first] + [f.result() for f in futs]


def _jit(fn):
    if not _HAVE_NUMBA:
        return fn
    return _nb.njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy")(fn)


# --------------------------------------------------------------------------- small helpers


_EYE6 = (1.0, 0.0, 0.0, 1.0, 0.0, 1.0)  # the six entries [J00, J01, J02, J11, J12, J22] of a symmetric 3 x 3
_ZERO6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def _jit_inline(fn):
    if not _HAVE_NUMBA:
        return fn
    return _nb.njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy", inline="always")(fn)


@_jit_inline
def _sym_add(J, wi, p, q):
    """``J + wi [1, p, q] [1, p, q]^T`` on the six entries of a symmetric 3 x 3 (a tuple: registers)."""
    return (J[0] + wi, J[1] + wi * p, J[2] + wi * q, J[3] + wi * p * p, J[4] + wi * p * q, J[5] + wi * q * q)


@_jit_inline
def _vec_add(r, wi, p, q):
    """``r + wi [1, p, q]`` (a 3-tuple)."""
    return (r[0] + wi, r[1] + wi * p, r[2] + wi * q)


@_jit
def _solve_sym3(a, b, c, d, e, f, g0, g1, g2, out):
    """``[[a, b, c], [b, d, e], [c, e, f]] x = g`` for a symmetric positive definite matrix; x -> out.

    LDL^T factorisation (Cholesky without square roots): backward stable for SPD matrices, also
    the badly conditioned ones of the NNLS dual (entries ``1 / d_i^2`` up to 1e12 beside 1), where
    Cramer's rule would cancel.
    """
    d0 = a
    l10 = b / d0
    l20 = c / d0
    d1 = d - l10 * b
    l21 = (e - l20 * b) / d1
    d2 = f - l20 * c - l21 * l21 * d1
    z0 = g0
    z1 = g1 - l10 * z0
    z2 = g2 - l20 * z0 - l21 * z1
    x2 = z2 / d2
    x1 = z1 / d1 - l21 * x2
    x0 = z0 / d0 - l10 * x1 - l20 * x2
    out[0] = x0
    out[1] = x1
    out[2] = x2


@_jit_inline
def _nnls_scratch(N):
    """Per-call work arrays of :func:`_contact_forces`: ``a1, a2, invD, s, work (N,)`` and ``y (3,)``."""
    return np.empty(N), np.empty(N), np.empty(N), np.empty(N), np.empty(N), np.empty(3)


@_jit_inline
def _pose_scratch(N):
    """Per-call work arrays of :func:`_pose_points`: ``xp, yp, zi, hh (N,)``."""
    return np.empty(N), np.empty(N), np.empty(N), np.empty(N)


@_jit_inline
def _rotate_point(P, pp, i, cr, sr, cp, sp):
    """Body point ``i`` of ``P[pp]`` rotated by ``R_y(pitch) R_x(roll)``: ``(px, a, x', y')`` with
    ``a = sin(roll) py + cos(roll) pz`` (its z is ``cos(pitch) a - sin(pitch) px``)."""
    px = P[pp, i, 0]
    py = P[pp, i, 1]
    pz = P[pp, i, 2]
    a = sr * py + cr * pz
    return px, a, cp * px + sp * a, cr * py - sr * pz


@_jit_inline
def _solve_model(J, rho, eps, r, out):
    """The pose solver's Gauss-Newton system ``(rho J + eps I) x = r`` (``J``: six entries); x -> out."""
    _solve_sym3(rho * J[0] + eps, rho * J[1], rho * J[2], rho * J[3] + eps, rho * J[4], rho * J[5] + eps, r[0], r[1], r[2], out)


@_jit_inline
def _corners(heights, m, u, v, H, W):
    """NaN-aware bilinear look-up (``sample_bilinear`` semantics) with its corner weights.

    Returns ``(h, i0, j0, w00, w10, w01, w11)``: the height (NaN outside the map or with no known
    corner) and the renormalised weights of the corners ``(i0, j0), (i0+1, j0), (i0, j0+1),
    (i0+1, j0+1)`` of map ``m`` (0 for unknown or outside corners, all 0 where h is NaN).
    """
    i0 = int(u)  # truncation: the floor for u >= 0 (only used once u, v are known to be in range)
    j0 = int(v)
    if u >= 0.0 and v >= 0.0 and u < H - 1 and v < W - 1:  # float tests: a huge u cannot wrap
        # all four corners inside: plain bilinear, kept when all four are known (NaN propagates)
        du = u - i0
        dv = v - j0
        h00 = heights[m, i0, j0]
        h10 = heights[m, i0 + 1, j0]
        h01 = heights[m, i0, j0 + 1]
        h11 = heights[m, i0 + 1, j0 + 1]
        ha = h00 + (h10 - h00) * du
        hb = h01 + (h11 - h01) * du
        h = ha + (hb - ha) * dv
        if math.isfinite(h):
            return h, i0, j0, (1.0 - du) * (1.0 - dv), du * (1.0 - dv), (1.0 - du) * dv, du * dv
    # general case: near or over the border, or an unknown corner
    if u < i0:
        i0 -= 1
    if v < j0:
        j0 -= 1
    du = u - i0
    dv = v - j0
    w00 = (1.0 - du) * (1.0 - dv)
    w10 = du * (1.0 - dv)
    w01 = (1.0 - du) * dv
    w11 = du * dv
    if not (u >= -0.5 and u <= H - 0.5 and v >= -0.5 and v <= W - 0.5):
        return np.nan, i0, j0, 0.0, 0.0, 0.0, 0.0
    in_i0 = i0 >= 0
    in_i1 = i0 + 1 < H
    in_j0 = j0 >= 0
    in_j1 = j0 + 1 < W
    if not (in_i0 and in_j0 and math.isfinite(heights[m, i0, j0])):
        w00 = 0.0
    if not (in_i1 and in_j0 and math.isfinite(heights[m, i0 + 1, j0])):
        w10 = 0.0
    if not (in_i0 and in_j1 and math.isfinite(heights[m, i0, j0 + 1])):
        w01 = 0.0
    if not (in_i1 and in_j1 and math.isfinite(heights[m, i0 + 1, j0 + 1])):
        w11 = 0.0
    den = w00 + w10 + w01 + w11
    if not den > 1e-9:
        return np.nan, i0, j0, 0.0, 0.0, 0.0, 0.0
    w00 /= den
    w10 /= den
    w01 /= den
    w11 /= den
    h = 0.0
    if w00 > 0.0:
        h += w00 * heights[m, i0, j0]
    if w10 > 0.0:
        h += w10 * heights[m, i0 + 1, j0]
    if w01 > 0.0:
        h += w01 * heights[m, i0, j0 + 1]
    if w11 > 0.0:
        h += w11 * heights[m, i0 + 1, j0 + 1]
    return h, i0, j0, w00, w10, w01, w11


@_jit_inline
def _height(coef, val, allknown, m, u, v, H, W):
    """Height at continuous indices ``(u, v)``: one gather of packed coefficients on a fully known
    grid (``coef (M, H + 2, W + 2, 4)``: ``h = a + b du + (c + d du) dv`` with the border
    replicated, i.e. one-sided interpolation in the outer half cell: the same values, tested), else
    the NaN-aware rule :func:`_corners` on the heights ``val (M, H, W)``."""
    if allknown:
        if not (u >= -0.5 and u <= H - 0.5 and v >= -0.5 and v <= W - 0.5):
            return np.nan
        uc = u + 1.0
        vc = v + 1.0
        iu = int(uc)  # truncation = floor: uc >= 0.5
        iv = int(vc)
        du = uc - iu
        dv = vc - iv
        return coef[m, iu, iv, 0] + coef[m, iu, iv, 1] * du + (coef[m, iu, iv, 2] + coef[m, iu, iv, 3] * du) * dv
    return _corners(val, m, u, v, H, W)[0]


def padded_grids(h: np.ndarray):
    """``(val, coef, allknown)`` for :func:`_height` from ``(M, H, W)`` heights (float32 / float64):
    the heights themselves, and for a fully known grid the packed per-cell coefficients."""
    M, H, W = h.shape
    val = np.ascontiguousarray(h)
    allknown = bool(np.isfinite(h).all())
    if not allknown:
        return val, np.zeros((1, 1, 1, 4), h.dtype), False
    pad = np.pad(h, ((0, 0), (1, 1), (1, 1)), mode="edge")
    coef = np.zeros((M, H + 2, W + 2, 4), h.dtype)
    v00 = pad[:, :-1, :-1]
    v10 = pad[:, 1:, :-1]
    v01 = pad[:, :-1, 1:]
    v11 = pad[:, 1:, 1:]
    coef[:, :-1, :-1, 0] = v00
    coef[:, :-1, :-1, 1] = v10 - v00
    coef[:, :-1, :-1, 2] = v01 - v00
    coef[:, :-1, :-1, 3] = v00 - v10 - v01 + v11
    return val, coef, True


# --------------------------------------------------------------------------- exact NNLS (3-unknown dual)


@_jit
def _nnls_one(a1, a2, invD, b0, b1, b2, n, y, s, work, newton_iters, max_iters):
    """Exact ``min_{lambda >= 0} |b - A lambda|^2 + sum D_i lambda_i^2`` for one sample.

    ``A`` has rows ``(1, a1_i, a2_i)``; ``invD_i = 1 / D_i`` (0 removes point i). Semismooth Newton
    on the three-unknown dual (module doc of :mod:`terrainstudio.physics.kkt`): full Newton steps
    while the active set changes, then (if it cycles) Newton with Armijo backtracking on the dual
    objective. ``y`` (3,) gets the dual solution (= the stationarity residual ``b - A lambda``);
    ``s`` (n,) gets ``a_i . y``; ``work`` (n,) is scratch (the active set). Returns the steps used.
    """
    sol = np.empty(3)
    y[0] = b0
    y[1] = b1
    y[2] = b2
    # Newton matrix J = I + sum_active a_i a_i^T / D_i of the active set at y = b
    J = _EYE6
    for i in range(n):
        p = a1[i]
        q = a2[i]
        act = 1.0 if (b0 + p * b1 + q * b2) > 0.0 else 0.0
        work[i] = act
        J = _sym_add(J, invD[i] * act, p, q)
    it = 0
    done = False
    while it < newton_iters:
        it += 1
        # on the current piece F(y) = J y - b: the Newton point is J^-1 b
        _solve_sym3(J[0], J[1], J[2], J[3], J[4], J[5], b0, b1, b2, sol)
        y[0] = sol[0]
        y[1] = sol[1]
        y[2] = sol[2]
        # one pass: the new active set, whether it changed, and the next Newton matrix
        same = True
        J = _EYE6
        for i in range(n):
            p = a1[i]
            q = a2[i]
            act = 1.0 if (sol[0] + p * sol[1] + q * sol[2]) > 0.0 else 0.0
            wi = invD[i]
            if act != work[i] and wi > 0.0:  # removed points (invD = 0) never matter
                same = False
            work[i] = act
            J = _sym_add(J, wi * act, p, q)
        if same:
            done = True
            break
    if not done:
        it += _nnls_armijo(a1, a2, invD, b0, b1, b2, n, y, s, work, max_iters)
    for i in range(n):
        s[i] = y[0] + a1[i] * y[1] + a2[i] * y[2]
    return it


@_jit
def _nnls_armijo(a1, a2, invD, b0, b1, b2, n, y, s, act, max_iters):
    """Globalised semismooth Newton (Armijo on the dual objective) from ``y``; steps used."""
    sol = np.empty(3)
    for i in range(n):
        s[i] = y[0] + a1[i] * y[1] + a2[i] * y[2]
    it = 0
    while it < max_iters:
        it += 1
        J = _EYE6
        au = (0.0, 0.0, 0.0)
        us = 0.0
        for i in range(n):
            if s[i] > 0.0:
                act[i] = 1.0
                wi = invD[i]
                p = a1[i]
                q = a2[i]
                J = _sym_add(J, wi, p, q)
                u = s[i] * wi
                au = _vec_add(au, u, p, q)
                us += u * s[i]
            else:
                act[i] = 0.0
        _solve_sym3(J[0], J[1], J[2], J[3], J[4], J[5], b0, b1, b2, sol)
        st0 = sol[0] - y[0]
        st1 = sol[1] - y[1]
        st2 = sol[2] - y[2]
        F0 = y[0] + au[0] - b0
        F1 = y[1] + au[1] - b1
        F2 = y[2] + au[2] - b2
        slope = F0 * st0 + F1 * st1 + F2 * st2
        psi0 = 0.5 * (y[0] * y[0] + y[1] * y[1] + y[2] * y[2]) + 0.5 * us - (b0 * y[0] + b1 * y[1] + b2 * y[2])
        tol = 1e-14 * (1.0 + abs(psi0))
        t = 1.0
        acc = False
        for _ in range(30):
            yt0 = y[0] + t * st0
            yt1 = y[1] + t * st1
            yt2 = y[2] + t * st2
            r2 = 0.0
            for i in range(n):
                r = s[i] + t * (st0 + a1[i] * st1 + a2[i] * st2)
                if r > 0.0:
                    r2 += r * r * invD[i]
            pt = 0.5 * (yt0 * yt0 + yt1 * yt1 + yt2 * yt2) + 0.5 * r2 - (b0 * yt0 + b1 * yt1 + b2 * yt2)
            if pt <= psi0 + 1e-4 * t * slope + tol:
                acc = True
                break
            t *= 0.5
        full = acc and t == 1.0
        if full:
            y[0] = sol[0]
            y[1] = sol[1]
            y[2] = sol[2]
        elif acc:
            y[0] += t * st0
            y[1] += t * st1
            y[2] += t * st2
        same = True
        for i in range(n):
            s[i] = y[0] + a1[i] * y[1] + a2[i] * y[2]
            if (s[i] > 0.0) != (act[i] > 0.0) and invD[i] > 0.0:
                same = False
        if full and same:
            break
    return it


@_jit
def _contact_forces(a1, a2, invD, b0, b1, b2, n, lam, k, y, s, work, newton_iters, max_iters):
    """The exact multipliers of one sample into ``lam[k]`` (:func:`_nnls_one`); returns the dual steps
    and the stationarity residual ``b - A lambda`` as ``(steps, r0, r1, r2)``."""
    it = _nnls_one(a1, a2, invD, b0, b1, b2, n, y, s, work, newton_iters, max_iters)
    r0 = b0
    r1 = b1
    r2 = b2
    for i in range(n):
        li = max(s[i], 0.0) * invD[i]
        lam[k, i] = li
        r0 -= li
        r1 -= li * a1[i]
        r2 -= li * a2[i]
    return it, r0, r1, r2


# --------------------------------------------------------------------------- pose solver


@_jit
def _pose_points(P, pp, N, coef, val, allknown, m, H, W, K, k, z, roll, pitch, xp, yp, zi, hh, unknown):
    """Pose the points of pose ``k`` at ``(z, roll, pitch)``; look their heights up.

    Writes ``xp = [R_y R_x p]_x``, ``yp = [R_y R_x p]_y`` (yaw-free), ``zi`` (heights of the points,
    relative to ``K[k, 4]``) and ``hh`` (terrain heights relative to ``K[k, 4]``, ``unknown`` where
    not known).
    """
    cr = math.cos(roll)
    sr = math.sin(roll)
    cp = math.cos(pitch)
    sp = math.sin(pitch)
    u0 = K[k, 0]
    v0 = K[k, 1]
    cy = K[k, 2]
    sy = K[k, 3]
    zref = K[k, 4]
    for i in range(N):
        px, a, x_, y_ = _rotate_point(P, pp, i, cr, sr, cp, sp)
        xp[i] = x_
        yp[i] = y_
        zi[i] = z + cp * a - sp * px
        h = _height(coef, val, allknown, m, u0 + cy * x_ - sy * y_, v0 + sy * x_ + cy * y_, H, W)
        hh[i] = h - zref if math.isfinite(h) else unknown


@_jit
def _merit(P, pp, N, w, hh, z, roll, pitch, rho):
    """``sum w_i z_i + rho / 2 sum max(0, h_i - z_i)^2`` at ``(z, roll, pitch)`` (heights frozen)."""
    cr = math.cos(roll)
    sr = math.sin(roll)
    cp = math.cos(pitch)
    sp = math.sin(pitch)
    lin = 0.0
    pen = 0.0
    for i in range(N):
        px = P[pp, i, 0]
        zz = z + cp * (sr * P[pp, i, 1] + cr * P[pp, i, 2]) - sp * px
        lin += w[i] * zz
        c = max(hh[i] - zz, 0.0)
        pen += c * c
    return lin + 0.5 * rho * pen


@_jit
def _plane_start(P, pp, N, hh, fin):
    """Roll and pitch of the least-squares plane ``h = a + b px + c py`` through the known heights."""
    n = 0.0
    mean = 0.0
    for i in range(N):
        if fin[i]:
            n += 1.0
            mean += hh[i]
    mean /= max(n, 1.0)
    sx = 0.0
    sy = 0.0
    sxx = 0.0
    syy = 0.0
    sxy = 0.0
    sh = 0.0
    shx = 0.0
    shy = 0.0
    for i in range(N):
        if fin[i]:
            px = P[pp, i, 0]
            py = P[pp, i, 1]
            hz = hh[i] - mean
            sx += px
            sy += py
            sxx += px * px
            syy += py * py
            sxy += px * py
            sh += hz
            shx += hz * px
            shy += hz * py
    ridge = 1e-3 * max(n, 1.0)
    sol = np.empty(3)
    _solve_sym3(n + 1e-6, sx, sy, sxx + ridge, sxy, syy + ridge, sh, shx, shy, sol)
    b = sol[1]
    c = sol[2]
    pitch = -min(max(math.atan(b), -1.2), 1.2)
    roll = math.asin(min(max(c / math.sqrt(1.0 + b * b + c * c), -0.93), 0.93))
    return roll, pitch


@_jit
def pose_kernel(coef, val, allknown, H, W, P, w, K, q_out, iters_out, bad_out, tol, max_iters, rho, step_max, delta):
    """Projected Gauss-Newton + Armijo for every pose (the algorithm of ``pose._iteration``).

    Args:
        coef, val, allknown: the grid from :func:`padded_grids` (M = 1 shared, or one map per pose).
        P: ``(1 or B, N, 3)`` body points; w: ``(N,)`` normalised masses.
        K: ``(B, 5)`` per pose: continuous cell indices ``u, v`` of base_link, ``cos(yaw) / res``,
            ``sin(yaw) / res``, and (output) ``zref``, the start height that z is relative to.
        q_out: ``(B, 3)`` output ``(z - zref, roll, pitch)``; iters_out ``(B,)`` (the iterations stop
        when the pose is feasible and the Newton step below ``0.1 tol``, or at ``max_iters``);
        bad_out: ``(B,)`` output: no known cell under the pose (it is skipped).

    Returns:
        the number of poses without a known cell under them.
    """
    B, N, M, Mp = K.shape[0], P.shape[1], val.shape[0], P.shape[0]
    xp, yp, zi, hh = _pose_scratch(N)
    c = np.empty(N)
    ar = np.empty(N)
    ap = np.empty(N)
    mk = np.empty(N)
    dz = np.empty(N)
    fin = np.empty(N, np.bool_)
    st = np.empty(3)
    eps = rho * 1e-4
    step_tol = 0.1 * tol
    n_bad = 0
    for k in range(B):
        m = k if M > 1 else 0
        pp = k if Mp > 1 else 0
        # ---- start: plane through the terrain under the robot, z so that no point penetrates
        K[k, 4] = 0.0
        _pose_points(P, pp, N, coef, val, allknown, m, H, W, K, k, 0.0, 0.0, 0.0, xp, yp, zi, hh, np.nan)
        any_known = False
        hmax0 = -np.inf
        for i in range(N):
            fin[i] = math.isfinite(hh[i])
            if fin[i]:
                any_known = True
                hmax0 = max(hmax0, hh[i])
        bad_out[k] = not any_known
        if not any_known:
            n_bad += 1
            continue
        roll, pitch = _plane_start(P, pp, N, hh, fin)
        _pose_points(P, pp, N, coef, val, allknown, m, H, W, K, k, 0.0, roll, pitch, xp, yp, zi, hh, np.nan)
        gap = -np.inf
        zmin = np.inf
        for i in range(N):
            zmin = min(zmin, zi[i])
            if math.isfinite(hh[i]):
                gap = max(gap, hh[i] - zi[i])
        zref = gap if math.isfinite(gap) else hmax0 - zmin
        K[k, 4] = zref
        z = 0.0
        # ---- iterations
        it = 0
        while it < max_iters:
            it += 1
            # 1. re-establish the point-cell correspondences; gradient, touching model, its rhs
            cp = math.cos(pitch)
            g = (0.0, 0.0, 0.0)  # merit gradient
            J = _ZERO6  # touching model: normal matrix / rho and right-hand side
            r = (0.0, 0.0, 0.0)
            pen = 0.0
            lin = 0.0
            nm = 0.0
            viol = -np.inf
            _pose_points(P, pp, N, coef, val, allknown, m, H, W, K, k, z, roll, pitch, xp, yp, zi, hh, -1e9)
            for i in range(N):
                zz = zi[i]
                ci = hh[i] - zz
                c[i] = ci
                a1 = cp * yp[i]
                a2 = -xp[i]
                ar[i] = a1
                ap[i] = a2
                viol = max(viol, ci)
                cpos = max(ci, 0.0)
                pen += cpos * cpos
                wi = w[i]
                lin += wi * zz
                g = _vec_add(g, wi - rho * cpos, a1, a2)
                tm = 1.0 if ci + delta > 0.0 else 0.0
                mk[i] = tm
                nm += tm
                J = _sym_add(J, tm, a1, a2)
                r = _vec_add(r, wi - rho * ci * tm, a1, a2)
            # 2. Gauss-Newton step of the touching model
            _solve_model(J, rho, eps, r, st)
            s0 = -st[0]
            s1 = -st[1]
            s2 = -st[2]
            # second active-set pass: drop the touching points the local model would pull down
            npull = 0
            for i in range(N):
                dzi = s0 + ar[i] * s1 + ap[i] * s2
                dz[i] = dzi
                if mk[i] > 0.0 and dzi - c[i] > 0.0:
                    npull += 1
            if npull > 0:
                J = _ZERO6
                r = (0.0, 0.0, 0.0)
                for i in range(N):
                    a1 = ar[i]
                    a2 = ap[i]
                    if mk[i] > 0.0 and not (dz[i] - c[i] > 0.0):
                        J = _sym_add(J, 1.0, a1, a2)
                        wr = w[i] - rho * c[i]
                    else:
                        wr = w[i]
                    r = _vec_add(r, wr, a1, a2)
                _solve_model(J, rho, eps, r, st)
                s0 = -st[0]
                s1 = -st[1]
                s2 = -st[2]
                for i in range(N):
                    dz[i] = s0 + ar[i] * s1 + ap[i] * s2
            newton = max(abs(s0), max(abs(s1), abs(s2)))
            ratio = max(abs(s0) / step_max[0], max(abs(s1) / step_max[1], abs(s2) / step_max[2]))
            scale = 1.0 / max(ratio, 1.0)
            s0 *= scale
            s1 *= scale
            s2 *= scale
            # 3. projection: stop at the first free point that would reach the terrain (delta deep);
            # touching points and upward motion give huge ratios
            t_hit = np.inf
            for i in range(N):
                num = c[i] - 1e6 * mk[i] - delta
                den = min(dz[i] * scale, -1e-12)
                t_hit = min(t_hit, num / den)
            t_hit = min(max(t_hit, 0.0), 1.0)
            s0 *= t_hit
            s1 *= t_hit
            s2 *= t_hit
            # 4. Armijo on the merit (heights frozen)
            phi0 = lin + 0.5 * rho * pen
            slope = g[0] * s0 + g[1] * s1 + g[2] * s2
            if slope > 0.0:  # the touching-model step is no descent direction: steepest descent
                f = 1.0 / (rho * (nm + 1.0))
                s0 = -g[0] * f
                s1 = -g[1] * f
                s2 = -g[2] * f
                ratio = max(abs(s0) / step_max[0], max(abs(s1) / step_max[1], abs(s2) / step_max[2]))
                sc = 1.0 / max(ratio, 1.0)
                s0 *= sc
                s1 *= sc
                s2 *= sc
                slope = g[0] * s0 + g[1] * s1 + g[2] * s2
            slack = 1e-7 * (1.0 + abs(phi0))
            if viol <= tol and newton <= step_tol:  # a fixed point
                break
            phit = _merit(P, pp, N, w, hh, z + s0, roll + s1, pitch + s2, rho)
            if not (phit <= phi0 + 1e-4 * slope + slack):
                curv = max(phit - phi0 - slope, 1e-30)
                t0 = min(max(-slope / (2.0 * curv), 1e-4), 0.5)
                t = 0.0
                for j in range(8):
                    tj = t0 * 0.5**j
                    pj = _merit(P, pp, N, w, hh, z + tj * s0, roll + tj * s1, pitch + tj * s2, rho)
                    if pj <= phi0 + 1e-4 * tj * slope + slack:
                        t = tj
                        break
                s0 *= t
                s1 *= t
                s2 *= t
            z += s0
            roll += s1
            pitch += s2
        q_out[k, 0] = z
        q_out[k, 1] = roll
        q_out[k, 2] = pitch
        iters_out[k] = it
    return n_bad


@_jit
def pose_final_kernel(coef, val, allknown, H, W, P, masses_g, K, q, tol, xs, ys, cyaw, syaw, max_violation, contact, heights, pts, lam, stat, newton_iters, max_iters):
    """Heights, violation, contacts, world points and contact forces at the solved poses.

    Contact forces: the exact eq. 4 multipliers over the contact points (within ``tol``), as the
    torch path's ``_final``; ``stat`` gets the relative stationarity residual ``|b - A lambda| / |b|``.
    """
    B, N, M, Mp = K.shape[0], P.shape[1], val.shape[0], P.shape[0]
    xp, yp, zi, hh = _pose_scratch(N)
    a1, a2, invD, s, work, y = _nnls_scratch(N)
    for k in range(B):
        m = k if M > 1 else 0
        pp = k if Mp > 1 else 0
        z = q[k, 0]
        roll = q[k, 1]
        pitch = q[k, 2]
        _pose_points(P, pp, N, coef, val, allknown, m, H, W, K, k, z, roll, pitch, xp, yp, zi, hh, np.nan)
        zref = K[k, 4]
        cp = math.cos(pitch)
        viol = -np.inf
        b0 = 0.0
        b1 = 0.0
        b2 = 0.0
        for i in range(N):
            ci = hh[i] - zi[i]
            heights[k, i] = hh[i] + zref
            a1[i] = cp * yp[i]
            a2[i] = -xp[i]
            mgi = masses_g[i]
            b0 += mgi
            b1 += mgi * a1[i]
            b2 += mgi * a2[i]
            if math.isfinite(ci):
                viol = max(viol, ci)
                contact[k, i] = ci >= -tol
            else:
                contact[k, i] = False
            if contact[k, i]:
                invD[i] = 1.0 / max(ci * ci, 1e-12)
            else:
                invD[i] = 0.0
            pts[k, i, 0] = xs[k] + cyaw[k] * xp[i] - syaw[k] * yp[i]
            pts[k, i, 1] = ys[k] + syaw[k] * xp[i] + cyaw[k] * yp[i]
            pts[k, i, 2] = zi[i] + zref
        max_violation[k] = viol
        _, r0, r1, r2 = _contact_forces(a1, a2, invD, b0, b1, b2, N, lam, k, y, s, work, newton_iters, max_iters)
        stat[k] = math.sqrt((r0 * r0 + r1 * r1 + r2 * r2) / (b0 * b0 + b1 * b1 + b2 * b2))


# --------------------------------------------------------------------------- KKT-loss


@_jit_inline
def _kkt_frame(poses, k, cen, mc, inv, H, W):
    """Per-sample constants: ``(cr, sr, cp, sp, cy, sy, u0, v0)`` of pose ``k``."""
    roll = poses[k, 3]
    pitch = poses[k, 4]
    yaw = poses[k, 5]
    u0 = (poses[k, 0] - cen[mc, 0]) * inv + (H - 1) / 2.0
    v0 = (poses[k, 1] - cen[mc, 1]) * inv + (W - 1) / 2.0
    return math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw), u0, v0


@_jit_inline
def _kkt_point(P, pp, i, cr, sr, cp, sp, cy, sy, u0, v0, inv):
    """Body point ``i`` posed: ``(u, v, z, x', y')`` (continuous cell indices, world z, yaw-free x, y)."""
    px, a, x_, y_ = _rotate_point(P, pp, i, cr, sr, cp, sp)
    z = cp * a - sp * px
    return u0 + (cy * x_ - sy * y_) * inv, v0 + (sy * x_ + cy * y_) * inv, z, x_, y_


@_jit
def kkt_forward_kernel(heights, P, mg, poses, res, cen, C, d_floor2, newton_iters, max_iters, d, lam, base, wts, out):
    """KKT-loss of every sample (doc 000 eq. 3, 4).

    Args:
        heights: ``(M, H, W)`` (float32 or float64; NaN unknown), M = 1 or B.
        P: ``(1 or B, N, 3)`` body points; mg: ``(N,)`` weights ``m_i g``.
        poses: ``(B, 6)``; res: cell size; cen: ``(1 or M, 2)`` map centres; C: feasibility weight.
        d: ``(B, N)`` out ``h_i - z_i`` (NaN unknown); lam: ``(B, N)`` out multipliers;
        base: ``(B, N)`` int32 out: flat index ``i0 W + j0`` of each point's first corner;
        wts: ``(B, N, 4)`` out: its corner weights (:func:`_corners`), what the backward needs;
        out: ``(B, 6)`` out ``[stationarity, complementarity, feasibility, |b|^2, dual steps, known]``.
    """
    B, N, Mp, Mc = poses.shape[0], P.shape[1], P.shape[0], cen.shape[0]
    M, H, W = heights.shape
    a1, a2, invD, s, work, y = _nnls_scratch(N)
    inv = 1.0 / res
    for k in range(B):
        m = k if M > 1 else 0
        pp = k if Mp > 1 else 0
        mc = k if Mc > 1 else 0
        cr, sr, cp, sp, cy, sy, u0, v0 = _kkt_frame(poses, k, cen, mc, inv, H, W)
        tz = poses[k, 2]
        b0 = 0.0
        b1 = 0.0
        b2 = 0.0
        known = 0
        for i in range(N):
            u, v, z, x_, y_ = _kkt_point(P, pp, i, cr, sr, cp, sp, cy, sy, u0, v0, inv)
            ar = cp * y_
            a1[i] = ar
            a2[i] = -x_
            b0 += mg[i]
            b1 += mg[i] * ar
            b2 -= mg[i] * x_
            h, i0, j0, w00, w10, w01, w11 = _corners(heights, m, u, v, H, W)
            base[k, i] = i0 * W + j0
            wts[k, i, 0] = w00
            wts[k, i, 1] = w10
            wts[k, i, 2] = w01
            wts[k, i, 3] = w11
            if math.isfinite(h):
                di = h - (tz + z)
                d[k, i] = di
                invD[i] = 1.0 / max(di * di, d_floor2)
                known += 1
            else:
                d[k, i] = np.nan
                invD[i] = 0.0
        out[k, 5] = known
        if known == 0:
            for i in range(N):
                lam[k, i] = 0.0
            continue
        it, r0, r1, r2 = _contact_forces(a1, a2, invD, b0, b1, b2, N, lam, k, y, s, work, newton_iters, max_iters)
        comp = 0.0
        feas = 0.0
        for i in range(N):
            if invD[i] > 0.0:
                li = lam[k, i]
                di = d[k, i]
                comp += (li * di) * (li * di)
                if di > 0.0:
                    feas += di * di
        out[k, 0] = r0 * r0 + r1 * r1 + r2 * r2  # |b - A lambda|^2
        out[k, 1] = comp
        out[k, 2] = C * feas
        out[k, 3] = b0 * b0 + b1 * b1 + b2 * b2
        out[k, 4] = it


@_jit
def kkt_backward_kernel(d, lam, base, wts, M, W, gc, gf, C, grad, ind, vals):
    """The heights' gradient: ``dL/dh_i = 2 d_i (gc lambda_i^2 + gf C [d_i > 0])`` onto each point's
    four bilinear corners (``base``, ``wts`` from the forward).

    Dense: ``grad (M, H * W)`` a zeroed buffer (M = 1: all samples add into the one shared map).
    Sparse (``grad`` with zero rows): COO entries into ``ind (3, n)`` (map, row, column) and
    ``vals (n,)``; with ``ind`` of zero columns too it only counts. Returns the number of entries.
    """
    B = d.shape[0]
    N = d.shape[1]
    dense = grad.shape[0] > 0
    count_only = (not dense) and ind.shape[1] == 0
    n = 0
    for k in range(B):
        m = k if M > 1 else 0
        ck = 2.0 * gc[k]
        fk = 2.0 * C * gf[k]
        for i in range(N):
            di = d[k, i]
            if not math.isfinite(di):
                continue
            li = lam[k, i]
            g = ck * li * li * di
            if di > 0.0:
                g += fk * di
            if g == 0.0:
                continue
            b0 = base[k, i]
            for c4 in range(4):
                wk = wts[k, i, c4]
                if wk != 0.0:
                    f = b0 + (W if (c4 & 1) else 0) + (c4 >> 1)
                    if dense:
                        grad[m, f] += g * wk
                    elif not count_only:
                        ind[0, n] = m
                        ind[1, n] = f // W
                        ind[2, n] = f % W
                        vals[n] = g * wk
                    n += 1
    return n
