"""Rotations: the single place where angle conventions and quaternion orders are converted.

Conventions (see docs/CONVENTIONS.md): angles in radians, ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``
(intrinsic z-y'-x'', i.e. ROS RPY). viser wants quaternions as ``wxyz``; rerun wants ``xyzw``.
Every other module converts through the functions here.

Example:
    >>> import numpy as np
    >>> R = rpy_to_matrix(0.0, 0.0, np.pi / 2)
    >>> np.allclose(R @ [1, 0, 0], [0, 1, 0])
    True
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "rpy_to_matrix",
    "matrix_to_rpy",
    "rpy_to_quat_wxyz",
    "rpy_to_quat_xyzw",
    "quat_wxyz_to_xyzw",
    "quat_xyzw_to_wxyz",
    "quat_wxyz_to_matrix",
    "rpy_to_matrix_torch",
    "wrap_angle",
]


def wrap_angle(a):
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def rpy_to_matrix(roll, pitch, yaw) -> np.ndarray:
    """Rotation matrices from roll, pitch, yaw.

    Args:
        roll, pitch, yaw: scalars or arrays of one shape ``S``.

    Returns:
        ``(*S, 3, 3)`` float64, ``R = Rz(yaw) Ry(pitch) Rx(roll)``.
    """
    r, p, y = np.broadcast_arrays(np.asarray(roll, float), np.asarray(pitch, float), np.asarray(yaw, float))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R = np.empty(r.shape + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def rpy_to_matrix_torch(roll: "torch.Tensor", pitch: "torch.Tensor", yaw: "torch.Tensor") -> "torch.Tensor":
    """Differentiable batched version of :func:`rpy_to_matrix`.

    Args:
        roll, pitch, yaw: ``(B,)`` tensors.

    Returns:
        ``(B, 3, 3)``.
    """
    import torch

    cr, sr, cp, sp, cy, sy = roll.cos(), roll.sin(), pitch.cos(), pitch.sin(), yaw.cos(), yaw.sin()
    row0 = torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1)
    row1 = torch.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1)
    row2 = torch.stack([-sp, cp * sr, cp * cr], -1)
    return torch.stack([row0, row1, row2], -2)


def matrix_to_rpy(R) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`rpy_to_matrix` (pitch in [-pi/2, pi/2]).

    Args:
        R: ``(*S, 3, 3)``.

    Returns:
        ``(roll, pitch, yaw)`` each of shape ``S``.
    """
    R = np.asarray(R, float)
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return roll, pitch, yaw


def rpy_to_quat_wxyz(roll, pitch, yaw) -> np.ndarray:
    """Quaternion ``(*S, 4)`` in ``wxyz`` order (viser) for ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    r, p, y = np.broadcast_arrays(np.asarray(roll, float), np.asarray(pitch, float), np.asarray(yaw, float))
    cr, sr = np.cos(r / 2), np.sin(r / 2)
    cp, sp = np.cos(p / 2), np.sin(p / 2)
    cy, sy = np.cos(y / 2), np.sin(y / 2)
    w = cy * cp * cr + sy * sp * sr
    x = cy * cp * sr - sy * sp * cr
    yq = cy * sp * cr + sy * cp * sr
    z = sy * cp * cr - cy * sp * sr
    return np.stack([w, x, yq, z], -1)


def quat_wxyz_to_xyzw(q) -> np.ndarray:
    """Reorder ``(..., 4)`` quaternions from ``wxyz`` (viser) to ``xyzw`` (rerun)."""
    q = np.asarray(q)
    return np.concatenate([q[..., 1:], q[..., :1]], -1)


def quat_xyzw_to_wxyz(q) -> np.ndarray:
    """Reorder ``(..., 4)`` quaternions from ``xyzw`` (rerun, ROS messages) to ``wxyz`` (viser)."""
    q = np.asarray(q)
    return np.concatenate([q[..., 3:], q[..., :3]], -1)


def rpy_to_quat_xyzw(roll, pitch, yaw) -> np.ndarray:
    """Quaternion ``(*S, 4)`` in ``xyzw`` order (rerun, ROS)."""
    return quat_wxyz_to_xyzw(rpy_to_quat_wxyz(roll, pitch, yaw))


def quat_wxyz_to_matrix(q) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` from unit quaternions ``(..., 4)`` in ``wxyz`` order."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R
