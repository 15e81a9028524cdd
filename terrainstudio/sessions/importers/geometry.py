"""Rigid transforms, pose interpolation and time alignment used by the importers.

All angle conversions go through :mod:`terrainstudio.core.rotations`. A pose is
``(x, y, z, roll, pitch, yaw)``; a transform is a ``(4, 4)`` (or ``(..., 4, 4)``) matrix ``T_a_b``
mapping points of frame ``b`` into frame ``a``: ``p_a = T_a_b[:3, :3] @ p_b + T_a_b[:3, 3]``.

Time alignment policy (docs/IMPORT.md): per-frame signals (IMU, joints, images, clouds) are
attached to the frame *nearest in time*, within a tolerance; poses at other times (a cloud's stamp)
are *interpolated* between the two neighbouring pose samples (linear in position, spherical-linear
in rotation), and clamped (not extrapolated) beyond the ends.
"""

from __future__ import annotations

import numpy as np

from terrainstudio.core.poses import matrix_to_pose, pose_to_matrix, rigid_transform
from terrainstudio.core.rotations import quat_wxyz_to_matrix

__all__ = [
    "OPTICAL_FORWARD",
    "register_depth",
    "transform_from_xyz_quat",
    "transform_from_pose",
    "pose_from_transform",
    "invert",
    "apply",
    "slerp_wxyz",
    "interpolate_transforms",
    "nearest_index",
    "quat_xyzw_to_matrix",
]


# ``T_base_optical`` of a camera optical frame (x right, y down, z forward, REP 103) looking along base_link +x
OPTICAL_FORWARD = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def quat_xyzw_to_matrix(q_xyzw) -> np.ndarray:
    """``(..., 4)`` ROS-order quaternions ``(x, y, z, w)`` -> ``(..., 3, 3)``."""
    q = np.asarray(q_xyzw, float)
    return quat_wxyz_to_matrix(np.concatenate([q[..., 3:], q[..., :3]], -1))


def transform_from_xyz_quat(xyz, q_xyzw) -> np.ndarray:
    """``xyz: (..., 3)``, ``q_xyzw: (..., 4)`` -> ``(..., 4, 4)``."""
    return rigid_transform(quat_xyzw_to_matrix(q_xyzw), xyz)


# a pose (..., 6) <-> (..., 4, 4): the one definition in terrainstudio.core.poses
transform_from_pose = pose_to_matrix
pose_from_transform = matrix_to_pose


def invert(T) -> np.ndarray:
    """Inverse of rigid transforms ``(..., 4, 4)``."""
    T = np.asarray(T, float)
    Ti = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    Ti[..., :3, :3] = Rt
    Ti[..., :3, 3] = -(Rt @ T[..., :3, 3:4])[..., 0]
    Ti[..., 3, 3] = 1.0
    return Ti


def apply(T, points) -> np.ndarray:
    """``T: (4, 4)``, ``points: (P, >=3)`` -> ``(P, 3)`` float64 transformed x, y, z."""
    p = np.asarray(points)[:, :3]
    return p @ np.asarray(T[:3, :3]).T + T[:3, 3]


def _matrix_to_wxyz(R) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` wxyz (w >= 0)."""
    R = np.asarray(R, float)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    q = np.empty(R.shape[:-2] + (4,))
    q[..., 0] = np.sqrt(np.maximum(0.0, 1 + m00 + m11 + m22)) / 2
    q[..., 1] = np.sqrt(np.maximum(0.0, 1 + m00 - m11 - m22)) / 2
    q[..., 2] = np.sqrt(np.maximum(0.0, 1 - m00 + m11 - m22)) / 2
    q[..., 3] = np.sqrt(np.maximum(0.0, 1 - m00 - m11 + m22)) / 2
    q[..., 1] = np.copysign(q[..., 1], R[..., 2, 1] - R[..., 1, 2])
    q[..., 2] = np.copysign(q[..., 2], R[..., 0, 2] - R[..., 2, 0])
    q[..., 3] = np.copysign(q[..., 3], R[..., 1, 0] - R[..., 0, 1])
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def slerp_wxyz(q0, q1, s) -> np.ndarray:
    """Spherical-linear interpolation of ``(..., 4)`` quaternions at fractions ``s: (...)``."""
    q0 = np.asarray(q0, float)
    q1 = np.asarray(q1, float)
    s = np.asarray(s, float)[..., None]
    dot = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    small = sin < 1e-9
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(small, 1 - s, np.sin((1 - s) * theta) / sin)
        b = np.where(small, s, np.sin(s * theta) / sin)
    q = a * q0 + b * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def interpolate_transforms(t_samples, T_samples, t_query) -> np.ndarray:
    """Interpolate a transform trajectory.

    Args:
        t_samples: ``(M,)`` int64 ns, non-decreasing.
        T_samples: ``(M, 4, 4)``.
        t_query: ``(Q,)`` int64 ns.

    Returns:
        ``(Q, 4, 4)``: linear in translation, slerp in rotation, clamped at both ends.
    """
    t = np.asarray(t_samples, np.int64)
    T = np.asarray(T_samples, float)
    tq = np.asarray(t_query, np.int64)
    if len(t) == 1:
        return np.repeat(T[:1], len(tq), 0)
    hi = np.clip(np.searchsorted(t, tq, side="right"), 1, len(t) - 1)
    lo = hi - 1
    span = (t[hi] - t[lo]).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(span > 0, (tq - t[lo]).astype(float) / span, 0.0)
    s = np.clip(s, 0.0, 1.0)
    q = _matrix_to_wxyz(T[:, :3, :3])
    qi = slerp_wxyz(q[lo], q[hi], s)
    out = np.zeros((len(tq), 4, 4))
    out[:, :3, :3] = quat_wxyz_to_matrix(qi)
    out[:, :3, 3] = T[lo, :3, 3] * (1 - s[:, None]) + T[hi, :3, 3] * s[:, None]
    out[:, 3, 3] = 1.0
    return out


def nearest_index(t_ref, t_query, tolerance_ns: int | None) -> np.ndarray:
    """Index into sorted ``t_ref (N,)`` of the nearest time for each ``t_query (Q,)``.

    Returns ``(Q,)`` int64, -1 where the nearest is farther than ``tolerance_ns`` (None = any).
    """
    t_ref = np.asarray(t_ref, np.int64)
    tq = np.asarray(t_query, np.int64)
    if len(t_ref) == 0:
        return np.full(len(tq), -1, np.int64)
    hi = np.clip(np.searchsorted(t_ref, tq), 0, len(t_ref) - 1)
    lo = np.clip(hi - 1, 0, len(t_ref) - 1)
    pick = np.where(np.abs(t_ref[lo] - tq) <= np.abs(t_ref[hi] - tq), lo, hi)
    if tolerance_ns is not None:
        pick = np.where(np.abs(t_ref[pick] - tq) <= tolerance_ns, pick, -1)
    return pick.astype(np.int64)


def register_depth(depth: np.ndarray, K_depth: np.ndarray, K_colour: np.ndarray, T_colour_depth: np.ndarray, colour_shape: tuple[int, int]) -> np.ndarray:
    """Depth image of one camera re-rendered into another (registration, e.g. a RealSense depth
    stream into its colour camera): every known depth pixel is back-projected, moved, and
    projected into the colour camera; where several land on one pixel the nearest wins (z-buffer).

    Args:
        depth: ``(h, w)`` float32 z-depth [m] of the depth camera, NaN unknown.
        K_depth, K_colour: ``(3, 3)`` pinhole intrinsics (pixel centres at integer coordinates).
        T_colour_depth: ``(4, 4)`` maps depth-optical points to colour-optical points.
        colour_shape: ``(H, W)`` of the colour image.

    Returns:
        ``(H, W)`` float32 z-depth in the colour camera, NaN where nothing projects (a depth image
        of lower resolution leaves holes; they are not filled).
    """
    d = np.asarray(depth, np.float32)
    v, u = np.nonzero(np.isfinite(d) & (d > 0))
    z = d[v, u].astype(np.float64)
    x = (u - K_depth[0, 2]) / K_depth[0, 0] * z
    y = (v - K_depth[1, 2]) / K_depth[1, 1] * z
    p = np.column_stack([x, y, z]) @ np.asarray(T_colour_depth)[:3, :3].T + np.asarray(T_colour_depth)[:3, 3]
    front = p[:, 2] > 1e-6
    p = p[front]
    uc = np.floor(K_colour[0, 0] * p[:, 0] / p[:, 2] + K_colour[0, 2] + 0.5).astype(np.int64)
    vc = np.floor(K_colour[1, 1] * p[:, 1] / p[:, 2] + K_colour[1, 2] + 0.5).astype(np.int64)
    H, W = colour_shape
    inside = (uc >= 0) & (uc < W) & (vc >= 0) & (vc < H)
    out = np.full(H * W, np.inf)
    np.minimum.at(out, vc[inside] * W + uc[inside], p[inside, 2])
    out[np.isinf(out)] = np.nan
    return out.reshape(H, W).astype(np.float32)
