"""Input validation shared by the physics functions (messages name argument, expected, found)."""

from __future__ import annotations

import numpy as np
import torch

from terrainstudio.robots import RobotModel

__all__ = ["check_robot", "batch_vector", "check_poses", "body_points"]


def check_robot(robot) -> RobotModel:
    if not isinstance(robot, RobotModel):
        raise ValueError(f"robot: expected a RobotModel (terrainstudio.robots.load_robot), found {type(robot).__name__}")
    P = np.asarray(robot.points)
    if P.ndim != 2 or P.shape[0] == 0 or P.shape[1] != 3:
        raise ValueError(f"robot: expected a non-empty (N, 3) point set, found points of shape {P.shape}")
    m = np.asarray(robot.masses)
    if m.shape != (P.shape[0],) or not np.all(m > 0):
        raise ValueError(f"robot: expected positive masses of shape ({P.shape[0]},), found shape {m.shape}")
    return robot


def batch_vector(v, name: str, B: int | None = None) -> np.ndarray:
    """``(B,)`` float64 from a scalar or 1-D array; NaN / inf rejected."""
    if isinstance(v, torch.Tensor):
        v = v.detach().cpu().numpy()
    a = np.asarray(v, np.float64)
    if a.ndim == 0:
        a = a[None] if B is None else np.full(B, float(a))
    if a.ndim != 1:
        raise ValueError(f"{name}: expected shape (B,), found {a.shape}")
    if B is not None and a.shape[0] != B:
        if a.shape[0] == 1:
            a = np.full(B, a[0])
        else:
            raise ValueError(f"{name}: expected shape ({B},) like x, found {a.shape}")
    bad = ~np.isfinite(a)
    if bad.any():
        raise ValueError(f"{name}: expected finite values, found {a[bad][:3].tolist()} at indices {np.flatnonzero(bad)[:5].tolist()}")
    return a


def check_poses(poses, B: int | None = None, name: str = "poses") -> torch.Tensor:
    """``(B, 6)`` pose tensor [x, y, z, roll, pitch, yaw]; NaN / inf rejected."""
    t = poses if isinstance(poses, torch.Tensor) else torch.as_tensor(np.asarray(poses, np.float64))
    if t.dim() == 1 and t.shape[0] == 6:
        t = t[None]
    if t.dim() != 2 or t.shape[1] != 6:
        raise ValueError(f"{name}: expected shape (B, 6) [x, y, z, roll, pitch, yaw], found {tuple(t.shape)}")
    if B is not None and t.shape[0] != B:
        raise ValueError(f"{name}: expected shape ({B}, 6) to match heights' batch {B}, found {tuple(t.shape)}")
    fin = torch.isfinite(t.detach())
    if not bool(fin.all()):
        rows = torch.nonzero(~fin.all(1)).flatten()[:5].tolist()
        raise ValueError(f"{name}: expected finite values, found NaN or inf in rows {rows}")
    return t


def body_points(robot: RobotModel, joint_angles, B: int) -> np.ndarray:
    """``(1, N, 3)`` or ``(B, N, 3)`` body-frame points for the joint angles."""
    P = robot.points if joint_angles is None else robot.points_at(joint_angles)
    if P.ndim == 2:
        return P[None]
    if P.shape[0] not in (1, B):
        raise ValueError(f"joint_angles: expected (J,) or ({B}, J) angles, found a batch of {P.shape[0]}")
    return P
