"""Contact / collision queries: signed clearance of every robot point above the terrain."""

from __future__ import annotations

import numpy as np
import torch

from terrainstudio.core import Heightmap

from ._checks import body_points, check_poses, check_robot
from ._grid import heights_to_tensor
from .kkt import kkt_system, sample_heights

__all__ = ["collision_query"]


def collision_query(heights, poses, robot, resolution: float = 0.1, center=(0.0, 0.0), joint_angles=None):
    """Signed clearance ``z_i - h(x_i, y_i)`` of every robot point (negative = in collision).

    Args:
        heights: ``(B, H, W)`` or ``(1, H, W)`` tensor / array, a Heightmap or a list of them
            (their resolution / centre override the arguments). NaN = unknown.
        poses: ``(B, 6)`` ``[x, y, z, roll, pitch, yaw]`` in the grid frame.
        robot: a :class:`~terrainstudio.robots.RobotModel`; joint_angles: as in :func:`solve_pose`.

    Returns:
        ``(B, N)`` clearance (NaN over unknown cells / outside the map): a torch tensor
        (differentiable w.r.t. heights and poses) when ``heights`` is a tensor, else numpy.
    """
    robot = check_robot(robot)
    as_tensor = isinstance(heights, torch.Tensor)
    dtype = heights.dtype if as_tensor and heights.dtype.is_floating_point else torch.float64
    if as_tensor:
        if heights.dim() == 2:
            heights = heights[None]
        if heights.dim() != 3:
            raise ValueError(f"heights: expected shape (B, H, W), found {tuple(heights.shape)}")
        t = heights
        cen = torch.as_tensor(np.asarray(center, np.float64), dtype=dtype).reshape(-1, 2)
        res = float(resolution)
        if not (np.isfinite(res) and res > 0):
            raise ValueError(f"resolution: expected a positive number of metres, found {resolution!r}")
    else:
        t, res, cen = heights_to_tensor(heights, resolution, center, dtype)
        cen = cen.to(dtype)
    p = check_poses(poses)
    B = p.shape[0]
    if t.shape[0] not in (1, B):
        raise ValueError(f"heights: expected a batch of 1 or {B} maps to match poses, found {t.shape[0]}")
    p = p.to(dtype)
    P = torch.as_tensor(body_points(robot, joint_angles, B), dtype=dtype)
    xw, yw, zw, _, _ = kkt_system(P, torch.as_tensor(robot.masses, dtype=dtype), p)
    clearance = zw - sample_heights(t, xw, yw, res, cen)
    return clearance if as_tensor else clearance.detach().numpy()
