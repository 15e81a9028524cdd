"""Frames, rotations, the Heightmap type and grid sampling."""

from .dem import bin_points, build_dem
from .gapfill import fill_heightmap, fill_linear, fill_plane, hole_mask
from . import grid as _grid
from .grid import *  # noqa: F403  the numpy grid geometry (its __all__)
from .heightmap import CATEGORICAL_LAYERS, HEIGHT_LAYERS, ROBOT_CENTRIC_RESOLUTION, ROBOT_CENTRIC_SHAPE, Heightmap
from .rotations import (
    matrix_to_rpy,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
    rpy_to_matrix,
    rpy_to_matrix_torch,
    rpy_to_quat_wxyz,
    rpy_to_quat_xyzw,
    wrap_angle,
)
from .poses import matrix_to_pose, pose_to_matrix, relative_pose, rigid_transform

_LAZY = {"sample_bilinear", "sample_nearest", "uv_to_world", "world_to_uv"}


def __getattr__(name):  # torch is imported only when the torch sampling functions are used
    if name in _LAZY:
        from . import sampling

        return getattr(sampling, name)
    raise AttributeError(f"module 'terrainstudio.core' has no attribute {name!r}")


__all__ = [
    "build_dem",
    "bin_points",
    "fill_linear",
    "fill_plane",
    "fill_heightmap",
    "hole_mask",
    "Heightmap",
    "HEIGHT_LAYERS",
    "CATEGORICAL_LAYERS",
    "ROBOT_CENTRIC_SHAPE",
    "ROBOT_CENTRIC_RESOLUTION",
    "rpy_to_matrix",
    "rpy_to_matrix_torch",
    "matrix_to_rpy",
    "rpy_to_quat_wxyz",
    "rpy_to_quat_xyzw",
    "quat_wxyz_to_xyzw",
    "quat_xyzw_to_wxyz",
    "wrap_angle",
    "rigid_transform",
    "pose_to_matrix",
    "matrix_to_pose",
    "relative_pose",
    "sample_bilinear",
    "sample_nearest",
    "world_to_uv",
    "uv_to_world",
    *_grid.__all__,
]
