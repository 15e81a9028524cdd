"""Estimate how an IMU is mounted on the robot (``R_base_imu``) from what it measured.

* **Tilt (2 degrees of freedom) from gravity.** While the robot stands still at the start of a
  recording, the accelerometer measures the reaction to gravity, ``a_imu = R_base_imu^T (0, 0, g)``
  on level ground: the mean of those samples is base_link's up axis in the IMU frame. The roll and
  pitch taking it to ``+z`` are the mounting up to a turn about the vertical (its RPY yaw).
* **The turn about the vertical (yaw) from the robot's own accelerations**, when odometry says it
  moved: the horizontal specific force in base_link is ``(dvx/dt - vy wz, dvy/dt + vx wz)``
  (forward acceleration, centripetal); the yaw that best turns the tilt-corrected IMU's
  horizontal accelerations onto it (a 2-D Procrustes fit on 0.5 s means) is the missing angle.
  Without such motion (or odometry) the yaw is unobservable and left 0 (reported). Without a
  still start, odometry still gives gravity: the same fit over the whole run (accelerations
  average out, gravity does not).

The robot is assumed near level while it stands still (on a slope of s rad the tilt estimate is
off by s). ``R_base_imu`` maps IMU-frame vectors to base_link, as ``imu_mount_rpy`` in the config.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from terrainstudio.core.rotations import matrix_to_rpy, rpy_to_matrix

__all__ = ["ImuMountEstimate", "estimate_imu_mount"]

GRAVITY = 9.80665


@dataclass
class ImuMountEstimate:
    """Result of :func:`estimate_imu_mount`.

    Attributes:
        rpy: ``[roll, pitch, yaw]`` rad of ``R_base_imu`` (the config's ``imu_mount_rpy``).
        R: ``(3, 3)`` ``R_base_imu``.
        static_s: length of the still period at the start used for gravity [s].
        n_static: IMU samples in it.
        gravity: mean accelerometer norm there [m/s^2].
        tilt_spread_deg: angular spread (std) of the single samples' up axis around the mean.
        yaw_observable: whether the robot's accelerations fixed the yaw about the vertical.
        yaw_fit: agreement of the yaw fit (normalised correlation, 1 = perfect); None when not fitted.
        yaw_std_deg: standard error of the fitted yaw [deg]; None when not fitted.
        note: one line for inspect / the manifest.
    """

    rpy: list[float]
    R: np.ndarray
    static_s: float
    n_static: int
    gravity: float
    tilt_spread_deg: float
    yaw_observable: bool
    yaw_fit: float | None
    note: str
    yaw_std_deg: float | None = None

    def as_dict(self) -> dict:
        return {
            "rpy": [round(float(v), 4) for v in self.rpy],
            "static_s": round(self.static_s, 2),
            "n_static": self.n_static,
            "gravity": round(self.gravity, 3),
            "tilt_spread_deg": round(self.tilt_spread_deg, 2),
            "yaw_observable": self.yaw_observable,
            "yaw_fit": None if self.yaw_fit is None else round(self.yaw_fit, 3),
            "yaw_std_deg": None if self.yaw_std_deg is None else round(self.yaw_std_deg, 2),
            "note": self.note,
        }


def _align_to_z(u: np.ndarray) -> np.ndarray:
    """The rotation ``R = Ry(pitch) Rx(roll)`` (RPY with yaw 0) with ``R @ u = (0, 0, 1)`` for a
    unit vector ``u`` (IMU-frame up): ``u = (-sin p, sin r cos p, cos r cos p)``."""
    u = np.asarray(u, float) / np.linalg.norm(u)
    pitch = float(np.arcsin(np.clip(-u[0], -1.0, 1.0)))
    roll = float(np.arctan2(u[1], u[2]))
    return rpy_to_matrix(roll, pitch, 0.0)


def _static_prefix(t: np.ndarray, acc: np.ndarray, gyro: np.ndarray, odom_t, odom_twist, gyro_max: float, acc_tol: float, speed_max: float) -> int:
    """Number of leading IMU samples during which the robot stands still."""
    still = (np.linalg.norm(gyro, axis=1) < gyro_max) & (np.abs(np.linalg.norm(acc, axis=1) - GRAVITY) < acc_tol)
    if odom_t is not None and len(odom_t):
        speed = np.abs(np.asarray(odom_twist, float))  # vx, vy, wz
        moving_t = np.asarray(odom_t)[(speed[:, 0] > speed_max) | (speed[:, 1] > speed_max) | (speed[:, 2] > gyro_max)]
        if len(moving_t):
            still &= t < moving_t[0]
    bad = np.flatnonzero(~still)
    return int(bad[0]) if len(bad) else len(t)


def _window_means(t: np.ndarray, x: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Means of ``x: (N, D)`` in time windows ``[edges[i], edges[i + 1])`` and which are non-empty."""
    b = np.searchsorted(edges, t, side="right") - 1
    ok = (b >= 0) & (b < len(edges) - 1)
    n = np.bincount(b[ok], minlength=len(edges) - 1)
    out = np.stack([np.bincount(b[ok], weights=x[ok, d], minlength=len(edges) - 1) for d in range(x.shape[1])], 1)
    has = n > 0
    out[has] /= n[has, None]
    return out, has


def _kabsch(a: np.ndarray, f: np.ndarray) -> np.ndarray:
    """The rotation ``R`` minimising ``sum |R a_k - f_k|^2`` (Wahba's problem, SVD solution)."""
    U, _, Vt = np.linalg.svd(a.T @ f)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T


def _yaw_rate_for_fit(t, a, g, ot, wz, R0, window_s: float, max_rms_deg_s: float) -> tuple[np.ndarray, str]:
    """The yaw rate ``(N,)`` at the odometry stamps for the specific-force prediction: the
    odometry's ``wz`` unless it disagrees with the gyro's rate about the up axis (the still
    start's gravity, else the whole run's mean accelerometer direction)."""
    up = R0.T @ np.array([0.0, 0.0, 1.0]) if R0 is not None else a.mean(0) / max(np.linalg.norm(a.mean(0)), 1e-9)
    gz = np.interp(ot, t, g @ up)
    dur = (ot[-1] - ot[0]) * 1e-9
    if dur < 2.0:
        return wz, ""
    edges = ot[0] + np.arange(0.0, dur, 1.0) * 1e9
    if len(edges) < 3:
        return wz, ""
    ts = (ot - ot[0]) * 1e-9
    cum_o = np.interp(edges, ot, np.r_[0.0, np.cumsum(0.5 * (wz[1:] + wz[:-1]) * np.diff(ts))])
    cum_g = np.interp(edges, ot, np.r_[0.0, np.cumsum(0.5 * (gz[1:] + gz[:-1]) * np.diff(ts))])
    rms = float(np.degrees(np.sqrt(np.mean((np.diff(cum_o) - np.diff(cum_g)) ** 2))))
    if rms <= max_rms_deg_s:
        return wz, ""
    return gz, f"; the odometry's yaw rate disagrees with the gyro ({rms:.1f} deg/s RMS of 1 s means): the gyro's rate about the up axis used"


def estimate_imu_mount(
    imu_t,
    acc,
    gyro,
    odom_t=None,
    odom_twist=None,
    min_static_s: float = 0.5,
    gyro_max: float = 0.05,
    acc_tol: float = 0.5,
    speed_max: float = 0.02,
    window_s: float = 0.5,
    min_excitation: float = 0.05,
    max_yaw_std_deg: float = 5.0,
    max_rate_rms_deg_s: float = 5.0,
) -> ImuMountEstimate | None:
    """Estimate ``R_base_imu`` (see the module docstring).

    Gravity comes from the still period at the start when there is one; with odometry the whole
    run also counts: in every ``window_s`` window the mean accelerometer vector is paired with the
    specific force odometry predicts in base_link, ``(dvx/dt - vy wz, dvy/dt + vx wz, g)`` (level
    ground), and the rotation best mapping one onto the other is solved (Wahba / Kabsch). Gravity
    dominates the tilt; the horizontal terms fix the yaw, which is kept only when the horizontal
    accelerations are large enough (``min_excitation`` RMS) and pin it down: the standard error
    of the fitted yaw, ``sqrt(s^2 / sum |f_xy|^2)`` with ``s^2`` the residual variance per axis, is
    below ``max_yaw_std_deg``. Else the yaw about the vertical is reported unobservable and set to 0.

    Args:
        imu_t: ``(M,)`` int64 ns, sorted; acc, gyro: ``(M, 3)`` in the IMU frame [m/s^2, rad/s].
        odom_t: ``(N,)`` int64 ns, sorted; odom_twist: ``(N, 3)`` ``vx, vy, wz`` in base_link.
        min_static_s: shortest still period at the start that counts as one.
        max_rate_rms_deg_s: when the odometry's yaw rate ``wz`` differs from the gyro's rate about
            the up axis by more than this (RMS of 1 s means; a slipping skid-steer), the
            centripetal term uses the gyro's rate instead (the rate about the up axis does not
            depend on the unknown yaw of the mounting).
        gyro_max, acc_tol, speed_max: what "still" means (rad/s; m/s^2 off g; m/s).

    Returns:
        the estimate, or None when there is nothing to estimate from (no still start and no
        odometry overlapping the IMU).
    """
    t = np.asarray(imu_t, np.int64)
    a = np.asarray(acc, float).reshape(-1, 3)
    g = np.asarray(gyro, float).reshape(-1, 3)
    if len(t) < 10:
        return None
    n = _static_prefix(t, a, g, odom_t, odom_twist, gyro_max, acc_tol, speed_max)
    static_s = (t[n - 1] - t[0]) * 1e-9 if n > 1 else 0.0
    has_static = n >= 10 and static_s >= min_static_s
    R0 = None
    mean = None
    if has_static:
        mean = a[:n].mean(0)
        R0 = _align_to_z(mean / np.linalg.norm(mean))

    R, fit, yaw_std, observable, why, used = None, None, None, False, "no odometry", "the still start"
    if odom_t is not None and len(odom_t) > 3:
        ot = np.asarray(odom_t, np.int64)
        tw = np.asarray(odom_twist, float).reshape(-1, 3)
        ts = (ot - ot[0]) * 1e-9
        dvx, dvy = np.gradient(tw[:, 0], ts), np.gradient(tw[:, 1], ts)
        wz, wz_note = _yaw_rate_for_fit(t, a, g, ot, tw[:, 2], R0, window_s, max_rate_rms_deg_s)
        f = np.column_stack([dvx - tw[:, 1] * wz, dvy + tw[:, 0] * wz, np.full(len(ot), GRAVITY)])
        step = int(window_s * 1e9)
        lo, hi = max(t[0], ot[0]), min(t[-1], ot[-1])
        edges = np.arange(lo, hi + step, step) if hi > lo else np.zeros(0, np.int64)
        if len(edges) > 3:
            fm, fh = _window_means(ot, f, edges)
            am, ah = _window_means(t, a, edges)
            ok = fh & ah
            fm, am = fm[ok], am[ok]
            R = _kabsch(am, fm)
            used = f"{len(am)} windows of {window_s} s (mean accelerometer vs odometry's specific force)"
            if R0 is None:
                # tilt only from the fit: the up axis it found, without its yaw
                R0 = _align_to_z(R.T @ np.array([0.0, 0.0, 1.0]))
                mean = am.mean(0)
            hm = (am @ R.T)[:, :2]
            excitation = float(np.sqrt(np.mean(np.sum(fm[:, :2] ** 2, 1))))
            hc, fc = hm[:, 0] + 1j * hm[:, 1], fm[:, 0] + 1j * fm[:, 1]
            den = np.sqrt(np.sum(np.abs(hc) ** 2) * np.sum(np.abs(fc) ** 2))
            fit = float(np.abs(np.sum(np.conj(hc) * fc)) / den) if den > 0 else 0.0
            s2 = float(np.mean(np.abs(hc - fc) ** 2)) / 2
            yaw_std = float(np.degrees(np.sqrt(s2 / max(np.sum(np.abs(fc) ** 2), 1e-12))))
            observable = excitation >= min_excitation and yaw_std <= max_yaw_std_deg
            why = f"horizontal accelerations RMS {excitation:.2f} m/s^2, yaw standard error {yaw_std:.1f} deg" + wz_note
    if R0 is None:
        return None
    if not observable:
        R = R0  # tilt only; yaw about the vertical unknown
    unit = a[:n] if has_static else a
    unit = unit / np.linalg.norm(unit, axis=1, keepdims=True)
    up = R.T @ np.array([0.0, 0.0, 1.0])
    spread = float(np.degrees(np.sqrt(np.mean(np.arccos(np.clip(unit @ up, -1, 1)) ** 2))))
    r, p, y = (float(v) for v in matrix_to_rpy(R))
    gravity_from = f"the first {static_s:.1f} s still ({n} samples)" if has_static else used
    note = (
        f"IMU mounting: tilt from gravity over {gravity_from}, "
        + (f"yaw from the robot's accelerations ({why})" if observable else f"yaw about the vertical not observable ({why}): 0 assumed")
        + f": imu_mount_rpy [{r:.4f}, {p:.4f}, {y:.4f}]"
    )
    return ImuMountEstimate([r, p, y], R, float(static_s if has_static else 0.0), int(n if has_static else 0), float(np.linalg.norm(mean)), spread, observable, fit, note, yaw_std)
