"""Compiled neighbourhood kernel (numba) of :func:`terrainstudio.learn.cot.features.compute_features`.

One pass per query over a 2D cell list (cells of ``r_geom`` in x, y; the 3 x 3 cells around the
query's cell hold every point within ``r_geom`` in 3D): it accumulates the moments of the
``r_geom`` sphere, the colour sums of the ``r_colour`` sphere, the height extremes and the
``k`` nearest neighbours (within ``r_geom``), then finishes the features with closed-form 3 x 3
symmetric eigen-decompositions. Queries run in parallel (``prange``); ``cache=True`` keeps the
compiled code.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

__all__ = ["cell_list", "neighbourhood_features"]


def cell_list(xy: np.ndarray, cell: float):
    """Sort points into 2D cells: ``(order, starts (nx * ny + 1,), x0, y0, nx, ny)``."""
    lo = xy.min(0) - 1e-9
    ij = np.floor((xy - lo) / cell).astype(np.int64)
    nx, ny = int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1
    key = ij[:, 0] * ny + ij[:, 1]
    order = np.argsort(key, kind="stable")
    counts = np.bincount(key, minlength=nx * ny)
    starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return order.astype(np.int64), starts, float(lo[0]), float(lo[1]), nx, ny


@nb.njit(cache=True, inline="always")
def _eigvals_sym3(a00, a01, a02, a11, a12, a22):
    """Eigenvalues l1 >= l2 >= l3 of a symmetric 3 x 3 matrix (trigonometric closed form)."""
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / 3.0
    if p1 <= 1e-30 * (a00 * a00 + a11 * a11 + a22 * a22 + 1e-300):
        e = np.sort(np.array([a00, a11, a22]))
        return e[2], e[1], e[0]
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
    p = math.sqrt(p2 / 6.0)
    b00, b11, b22 = (a00 - q) / p, (a11 - q) / p, (a22 - q) / p
    b01, b02, b12 = a01 / p, a02 / p, a12 / p
    detb = b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    r = min(max(detb / 2.0, -1.0), 1.0)
    phi = math.acos(r) / 3.0
    e1 = q + 2.0 * p * math.cos(phi)
    e3 = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    e2 = 3.0 * q - e1 - e3
    return e1, e2, e3


@nb.njit(cache=True, inline="always")
def _smallest_eigvec(a00, a01, a02, a11, a12, a22, lam):
    """Unit eigenvector of eigenvalue ``lam``: the longest cross product of two rows of A - lam I."""
    r0x, r0y, r0z = a00 - lam, a01, a02
    r1x, r1y, r1z = a01, a11 - lam, a12
    r2x, r2y, r2z = a02, a12, a22 - lam
    c0x, c0y, c0z = r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x
    c1x, c1y, c1z = r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x
    c2x, c2y, c2z = r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x
    n0 = c0x * c0x + c0y * c0y + c0z * c0z
    n1 = c1x * c1x + c1y * c1y + c1z * c1z
    n2 = c2x * c2x + c2y * c2y + c2z * c2z
    if n0 >= n1 and n0 >= n2:
        vx, vy, vz, nn = c0x, c0y, c0z, n0
    elif n1 >= n2:
        vx, vy, vz, nn = c1x, c1y, c1z, n1
    else:
        vx, vy, vz, nn = c2x, c2y, c2z, n2
    if nn <= 1e-300:
        return 0.0, 0.0, 0.0, False
    s = 1.0 / math.sqrt(nn)
    return vx * s, vy * s, vz * s, True


@nb.njit(cache=True, inline="always")
def _add_moments(sxx, sxy, sxz, syy, syz, szz, dx, dy, dz):
    """The six second moments plus the outer product of ``(dx, dy, dz)`` (upper triangle)."""
    return (sxx + dx * dx, sxy + dx * dy, sxz + dx * dz,
            syy + dy * dy, syz + dy * dz, szz + dz * dz)


@nb.njit(cache=True, parallel=True)
def neighbourhood_features(P, C, LAB, H, Q, HQ, starts, x0, y0, nx, ny, cell, r_col, r_geo, k, normal, own, out, counts):
    """Fill ``out (M, 23)`` and ``counts (M,)`` (see features.compute_features for the columns).

    P: (N, 3) points (plane-centred), C / LAB: (N, 3) colours, H: (N,) heights, all **in cell order**
    (row t is the cloud's point ``sorted[t]``); Q: (M, 3) queries (best in cell order too), HQ: (M,)
    their heights; own: (M,) position in the cell order of each query's own (nearest) point.
    """
    M = Q.shape[0]
    rc2 = r_col * r_col
    rg2 = r_geo * r_geo
    chunk = 4096
    n_chunks = (M + chunk - 1) // chunk
    for ch in nb.prange(n_chunks):  # per chunk of queries: the k-NN buffers are allocated once
        kd = np.empty(k)
        ki = np.empty(k, np.int64)
        for m in range(ch * chunk, min(M, (ch + 1) * chunk)):
            _one_query(P, C, LAB, H, Q, HQ, starts, x0, y0, nx, ny, cell, rc2, rg2, k, normal, own, out, counts, m, kd, ki)


@nb.njit(cache=True)
def _one_query(P, C, LAB, H, Q, HQ, starts, x0, y0, nx, ny, cell, rc2, rg2, k, normal, own, out, counts, m, kd, ki):
    """One query of :func:`neighbourhood_features` (``kd`` / ``ki``: its k-NN buffers)."""
    qx, qy, qz = Q[m, 0], Q[m, 1], Q[m, 2]
    ci = int(math.floor((qx - x0) / cell))
    cj = int(math.floor((qy - y0) / cell))
    n = 0.0
    sx = sy = sz = sxx = sxy = sxz = syy = syz = szz = 0.0
    sh = shh = 0.0
    hmin = 1e300
    hmax = -1e300
    nc = 0.0
    c0 = c1 = c2 = c3 = c4 = c5 = 0.0
    kd[:] = np.inf
    ki[:] = -1
    for di in range(-1, 2):
        ii = ci + di
        if ii < 0 or ii >= nx:
            continue
        for dj in range(-1, 2):
            jj = cj + dj
            if jj < 0 or jj >= ny:
                continue
            c = ii * ny + jj
            for p in range(starts[c], starts[c + 1]):  # points are stored in cell order
                dx = P[p, 0] - qx
                dy = P[p, 1] - qy
                dz = P[p, 2] - qz
                d2 = dx * dx + dy * dy + dz * dz
                if d2 > rg2:
                    continue
                n += 1.0
                sx += dx
                sy += dy
                sz += dz
                sxx, sxy, sxz, syy, syz, szz = _add_moments(sxx, sxy, sxz, syy, syz, szz, dx, dy, dz)
                h = H[p]
                sh += h
                shh += h * h
                hmin = min(hmin, h)
                hmax = max(hmax, h)
                if d2 <= rc2:
                    nc += 1.0
                    c0 += C[p, 0]
                    c1 += C[p, 1]
                    c2 += C[p, 2]
                    c3 += LAB[p, 0]
                    c4 += LAB[p, 1]
                    c5 += LAB[p, 2]
                if d2 < kd[k - 1] or (d2 == kd[k - 1] and p < ki[k - 1]):
                    s = k - 1
                    while s > 0 and (kd[s - 1] > d2 or (kd[s - 1] == d2 and ki[s - 1] > p)):
                        kd[s] = kd[s - 1]
                        ki[s] = ki[s - 1]
                        s -= 1
                    kd[s] = d2
                    ki[s] = p
    o = own[m]
    for a in range(3):
        out[m, a] = C[o, a]
        out[m, 3 + a] = LAB[o, a]
    if nc > 0:
        out[m, 6], out[m, 7], out[m, 8] = c0 / nc, c1 / nc, c2 / nc
        out[m, 9], out[m, 10], out[m, 11] = c3 / nc, c4 / nc, c5 / nc
    else:
        for a in range(6):
            out[m, 6 + a] = out[m, a]
    counts[m] = int(n)
    out[m, 12] = HQ[m]
    if n > 0:
        hm = sh / n
        out[m, 13] = hm
        out[m, 14] = math.sqrt(max(shh / n - hm * hm, 0.0))
        out[m, 15] = hmax - hmin
    else:
        out[m, 13] = HQ[m]
    if n >= 3:
        mx, my, mz = sx / n, sy / n, sz / n
        l1, l2, l3 = _eigvals_sym3(sxx / n - mx * mx, sxy / n - mx * my, sxz / n - mx * mz,
                                   syy / n - my * my, syz / n - my * mz, szz / n - mz * mz)
        l1, l2, l3 = max(l1, 0.0), max(l2, 0.0), max(l3, 0.0)
        if l1 > 1e-12:
            out[m, 16] = (l1 - l2) / l1
            out[m, 17] = (l2 - l3) / l1
            out[m, 18] = l3 / l1
            out[m, 19] = l3 / (l1 + l2 + l3)
    # plane through the k nearest neighbours
    kn = 0
    mx = my = mz = 0.0
    for s in range(k):
        if ki[s] >= 0:
            kn += 1
            mx += P[ki[s], 0]
            my += P[ki[s], 1]
            mz += P[ki[s], 2]
    ok = False
    vx = vy = vz = 0.0
    if kn >= 3:
        mx /= kn
        my /= kn
        mz /= kn
        a00 = a01 = a02 = a11 = a12 = a22 = 0.0
        for s in range(k):
            if ki[s] >= 0:
                a00, a01, a02, a11, a12, a22 = _add_moments(a00, a01, a02, a11, a12, a22,
                                                             P[ki[s], 0] - mx, P[ki[s], 1] - my, P[ki[s], 2] - mz)
        l1, l2, l3 = _eigvals_sym3(a00, a01, a02, a11, a12, a22)
        vx, vy, vz, ok = _smallest_eigvec(a00, a01, a02, a11, a12, a22, l3)
    if ok:
        if vx * normal[0] + vy * normal[1] + vz * normal[2] < 0:
            vx, vy, vz = -vx, -vy, -vz
        out[m, 20], out[m, 21], out[m, 22] = vx, vy, vz
    else:
        out[m, 20], out[m, 21], out[m, 22] = normal[0], normal[1], normal[2]
