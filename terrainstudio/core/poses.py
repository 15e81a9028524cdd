"""Poses ``(x, y, z, roll, pitch, yaw)``: 4 x 4 matrices, relative poses, angle wrapping (numpy).

The one place where a pose becomes a rigid transform ``T`` (``p_a = T[:3, :3] p_b + T[:3, 3]``)
and where poses are re-expressed in the gravity- and yaw-aligned frame of another pose (the
frame of robot-centric maps, docs/CONVENTIONS.md). Angle conversions are those of
:mod:`terrainstudio.core.rotations`.

Example:
    >>> import numpy as np
    >>> T = pose_to_matrix([1.0, 2.0, 3.0, 0.0, 0.0, np.pi / 2])
    >>> np.allclose(T[:3, :3] @ [1, 0, 0] + T[:3, 3], [1, 3, 3])
    True
"""

from __future__ import annotations

import numpy as np

from .rotations import matrix_to_rpy, rpy_to_matrix, wrap_angle

__all__ = ["rigid_transform", "pose_to_matrix", "matrix_to_pose", "relative_pose", "wrap_angle"]


def rigid_transform(R, t) -> np.ndarray:
    """``(..., 4, 4)`` float64 from rotations ``R: (..., 3, 3)`` and translations ``t: (..., 3)``."""
    R = np.asarray(R, float)
    t = np.asarray(t, float)
    S = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(S + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def pose_to_matrix(pose) -> np.ndarray:
    """``pose: (..., 6)`` ``[x, y, z, roll, pitch, yaw]`` -> ``(..., 4, 4)`` (``R = Rz Ry Rx``)."""
    pose = np.asarray(pose, float)
    return rigid_transform(rpy_to_matrix(pose[..., 3], pose[..., 4], pose[..., 5]), pose[..., :3])


def matrix_to_pose(T) -> np.ndarray:
    """``(..., 4, 4)`` -> ``(..., 6)`` ``[x, y, z, roll, pitch, yaw]`` (pitch in [-pi/2, pi/2])."""
    T = np.asarray(T, float)
    r, p, y = matrix_to_rpy(T[..., :3, :3])
    return np.concatenate([T[..., :3, 3], np.stack([r, p, y], -1)], -1)


def relative_pose(pose, ref) -> np.ndarray:
    """Poses ``(B, 6)`` (or ``(6,)``) expressed in the gravity- and yaw-aligned frame of ``ref: (6,)``.

    Returns ``(B, 6)`` ``[x, y, z, roll, pitch, yaw]`` with x, y rotated by ``-yaw_ref``, z minus
    ``z_ref``, yaw minus ``yaw_ref`` (wrapped to [-pi, pi)), roll and pitch unchanged.
    """
    p = np.atleast_2d(np.asarray(pose, float))
    ref = np.asarray(ref, float)
    c, s = np.cos(ref[5]), np.sin(ref[5])
    dx, dy = p[:, 0] - ref[0], p[:, 1] - ref[1]
    out = p.copy()
    out[:, 0] = c * dx + s * dy
    out[:, 1] = -s * dx + c * dy
    out[:, 2] = p[:, 2] - ref[2]
    out[:, 5] = wrap_angle(p[:, 5] - ref[5])
    return out
