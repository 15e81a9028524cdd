"""Wheel odometry fused with an IMU: the heading from the IMU, the distance from the wheels.

Skid-steer and tracked robots slip when they turn, so their wheel odometry over- or under-turns
(on a real skid-steer bag the odometry's heading turned 7x more than the gyro); the distance a
wheel rolled along the body is far more reliable than the heading integrated from the difference
of two wheel speeds. The importer's ``fused`` pose source therefore keeps the odometry's
*translation increments in the body frame* and re-rotates them with the IMU's heading:

* **Heading: a complementary filter at the IMU rate.** The gyro's yaw rate (body rates turned into
  the rate of the RPY yaw, ``psi' = (sin(roll) w_y + cos(roll) w_z) / cos(pitch)``) is integrated;
  when the IMU reports an orientation its yaw pulls the integral with time constant ``tau_s``
  (``psi += dt / (tau + dt) * wrap(psi_imu - psi)``): the gyro for the short term, the IMU's own
  (usually magnetometer- or filter-referenced) yaw for the long term. Without an orientation it is
  the gyro integral alone. The result is offset so that it starts at the odometry's first heading.
* **Position: the odometry's own increments**, ``dp_k = p_k - p_{k-1}``, turned by the heading
  correction ``d = psi_fused - psi_odom`` (the mean of its values at both ends of the step):
  ``p_fused_k = p_fused_{k-1} + Rz(d) dp_k``. When odometry and IMU agree (``d = 0``) the fused
  path *is* the odometry's (it differs by the heading difference times the distance); z, roll and pitch are those of the odometry (or of the
  IMU orientation for planar odometry, as without fusion).

Why a complementary filter rather than an EKF as in robot_localization: the importer works offline
on a whole recording and has one question to answer (which heading is right); the covariances an
EKF needs are the weak point of real recordings (zero or constant placeholders in most bags, the
synthetic ones included), and with them wrong the EKF weighs the slipping odometry's yaw rate as
much as the gyro. A filter with one time constant, in which the odometry has no say on the
heading, is deterministic, needs no tuning per robot and is tested against an independent
integration (tests/test_import_fusion.py).

:func:`heading_rate_check` compares the odometry's and the IMU's heading rates (1 s window means)
so the importer can warn, with figures, when they disagree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["imu_heading", "fuse_odometry_heading", "heading_rate_check", "HeadingCheck", "yaw_rate_from_gyro"]

# disagreement thresholds (docs/IMPORT.md): windowed RMS rate difference, and total turn ratio
RATE_RMS_WARN_DEG_S = 5.0
TURN_RATIO_WARN = 1.5


def yaw_rate_from_gyro(gyro_base, roll=None, pitch=None) -> np.ndarray:
    """Rate of the RPY yaw ``(M,)`` [rad/s] from body rates ``gyro_base: (M, 3)`` (base_link) at
    attitudes ``roll, pitch: (M,)`` (None = level: the body z rate)."""
    g = np.asarray(gyro_base, float).reshape(-1, 3)
    if roll is None or pitch is None:
        return g[:, 2].copy()
    r, p = np.asarray(roll, float), np.asarray(pitch, float)
    return (np.sin(r) * g[:, 1] + np.cos(r) * g[:, 2]) / np.maximum(np.cos(p), 1e-3)


def imu_heading(imu_t, gyro_base, yaw_imu=None, roll=None, pitch=None, tau_s: float | None = 2.0) -> np.ndarray:
    """The complementary-filter heading ``(M,)`` [rad, unwrapped] at the IMU stamps.

    Args:
        imu_t: ``(M,)`` int64 ns, increasing.
        gyro_base: ``(M, 3)`` angular rates in base_link [rad/s].
        yaw_imu: ``(M,)`` yaw of the IMU orientation (base_link in the IMU's world) or None.
        roll, pitch: ``(M,)`` attitude for the yaw-rate conversion (None = level).
        tau_s: time constant pulling the gyro integral to ``yaw_imu`` (None / inf: gyro only).

    Returns:
        heading starting at ``yaw_imu[0]`` (or 0 without an orientation).
    """
    t = np.asarray(imu_t, np.int64)
    rate = yaw_rate_from_gyro(gyro_base, roll, pitch)
    dt = np.diff(t) * 1e-9
    use_orient = yaw_imu is not None and tau_s is not None and np.isfinite(tau_s)
    psi = np.empty(len(t))
    psi[0] = float(yaw_imu[0]) if yaw_imu is not None else 0.0
    if not use_orient:
        psi[1:] = psi[0] + np.cumsum(0.5 * (rate[1:] + rate[:-1]) * dt)
        return psi
    ref = np.unwrap(np.asarray(yaw_imu, float))
    for k in range(1, len(t)):  # trapezoidal gyro step, then the pull towards the orientation's yaw
        p = psi[k - 1] + 0.5 * (rate[k] + rate[k - 1]) * dt[k - 1]
        psi[k] = p + dt[k - 1] / (tau_s + dt[k - 1]) * (ref[k] - p)
    return psi


def fuse_odometry_heading(odom_T, odom_yaw, fused_yaw) -> np.ndarray:
    """Re-rotate an odometry path with another heading.

    Args:
        odom_T: ``(N, 4, 4)`` odometry poses (base_link in the odometry frame).
        odom_yaw: ``(N,)`` their unwrapped yaw.
        fused_yaw: ``(N,)`` the heading to use instead (unwrapped, same start).

    Returns:
        ``(N, 4, 4)``: translation increments turned by ``Rz(d)`` (``d = fused - odom``, step mean),
        rotations ``Rz(d_k) @ R_odom_k``.
    """
    T = np.asarray(odom_T, float)
    d = np.asarray(fused_yaw, float) - np.asarray(odom_yaw, float)
    dm = 0.5 * (d[1:] + d[:-1])
    step = np.diff(T[:, :3, 3], axis=0)
    c, s = np.cos(dm), np.sin(dm)
    turned = np.column_stack([c * step[:, 0] - s * step[:, 1], s * step[:, 0] + c * step[:, 1], step[:, 2]])
    out = T.copy()
    out[1:, :3, 3] = T[0, :3, 3] + np.cumsum(turned, axis=0)
    cz, sz = np.cos(d), np.sin(d)
    Rz = np.zeros((len(d), 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = cz, -sz, sz, cz, 1.0
    out[:, :3, :3] = Rz @ T[:, :3, :3]
    return out


@dataclass
class HeadingCheck:
    """Odometry against IMU heading (see :func:`heading_rate_check`)."""

    duration_s: float
    odom_turn_deg: float  # total |turn| of the odometry heading
    imu_turn_deg: float
    odom_net_deg: float  # net turn (end - start)
    imu_net_deg: float
    rate_rms_deg_s: float  # RMS difference of 1 s window mean rates
    disagree: bool

    def as_dict(self) -> dict:
        return {k: (round(v, 2) if isinstance(v, float) else v) for k, v in self.__dict__.items()}

    def message(self) -> str:
        return (
            f"odometry and IMU headings disagree over {self.duration_s:.0f} s: the odometry turned {self.odom_turn_deg:.0f} deg "
            f"(net {self.odom_net_deg:+.0f}), the IMU {self.imu_turn_deg:.0f} deg (net {self.imu_net_deg:+.0f}); "
            f"heading rates differ by {self.rate_rms_deg_s:.1f} deg/s RMS (1 s means; warn above {RATE_RMS_WARN_DEG_S} deg/s "
            f"or a turn ratio above {TURN_RATIO_WARN})"
        )


def heading_rate_check(t, odom_yaw, imu_yaw, window_s: float = 1.0) -> HeadingCheck:
    """Compare two unwrapped headings ``(N,)`` sampled at the same stamps ``t: (N,)`` int64 ns.

    The rates are compared as means over ``window_s`` windows (gyro noise averages out); the
    headings disagree when that RMS difference exceeds :data:`RATE_RMS_WARN_DEG_S` or one total
    turn is more than :data:`TURN_RATIO_WARN` times the other (both above 10 deg).
    """
    t = np.asarray(t, np.int64)
    a, b = np.unwrap(np.asarray(odom_yaw, float)), np.unwrap(np.asarray(imu_yaw, float))
    dur = float((t[-1] - t[0]) * 1e-9) if len(t) > 1 else 0.0
    ta, tb = float(np.degrees(np.abs(np.diff(a)).sum())), float(np.degrees(np.abs(np.diff(b)).sum()))
    rms = 0.0
    if dur > 2 * window_s:
        edges = t[0] + np.arange(0, dur + window_s, window_s) * 1e9
        ia, ib = np.interp(edges, t, a), np.interp(edges, t, b)
        rms = float(np.degrees(np.sqrt(np.mean((np.diff(ia) - np.diff(ib)) ** 2)) / window_s))
    big, small = max(ta, tb), min(ta, tb)
    ratio_bad = big > 10.0 and big > TURN_RATIO_WARN * max(small, 1e-9)
    return HeadingCheck(dur, ta, tb, float(np.degrees(a[-1] - a[0])), float(np.degrees(b[-1] - b[0])), rms, bool(rms > RATE_RMS_WARN_DEG_S or ratio_bad))
