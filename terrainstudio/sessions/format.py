"""Session format v1: the one place that names every file, its dtype and its shape.

A session is one folder per recorded run (see ``docs/SESSION_FORMAT.md``)::

    <session>/
      manifest.json                      schema_version 1, robot, sensors, frames, units, counts, files
      frames/t_ns.npy            (N,)      int64   ns, strictly increasing
      frames/pose.npy            (N, 6)    float64 x, y, z [m], roll, pitch, yaw [rad] of base_link in map
      frames/odom.npy            (N, 6)    float64 same layout, odometry estimate           (optional)
      frames/imu.npy             (N, 6)    float64 ax, ay, az [m/s^2], wx, wy, wz [rad/s]   (optional)
      frames/joints.npy          (N, J)    float64 joint angles [rad]                       (optional)
      frames/flipper_mode.npy    (N,)      int32   index into flipper_mode_names            (optional)
      frames/velocity.npy        (N, 3)    float64 vx, vy [m/s], wz [rad/s] in base_link    (optional)
      frames/power.npy           (N,)      float64 W                                        (optional)
      frames/foot_force.npy      (N, F, 3) float64 N, per foot, base_link                   (optional)
      frames/foot_contact.npy    (N, F)    bool                                             (optional)
      frames/foot_positions.npy  (N, F, 3) float64 m, map                                   (optional)
      frames/gps.npy             (N, 6)    float64 lat, lon [deg], alt [m], status, std_h [m], dt [s] (optional)
      keyframes/frame_index.npy  (K,)      int64   strictly increasing frame numbers
      keyframes/sparse.npy       (K, H, W) float32 robot-centric sparse input heights, NaN unknown
      keyframes/ground_truth.npy (K, H, W) float32 robot-centric dense ground truth, NaN unknown
      keyframes/features.npy     (K, C, H, W) float32 visual feature channels              (optional)
      lidar/frame_index.npy      (S,)      int64
      lidar/offsets.npy          (S + 1,)  int64   scan s = points[offsets[s]:offsets[s + 1]]
      lidar/points.npy           (P, 4)    float32 x, y, z [m] in base_link at that frame, intensity
      cameras/<c>/frame_index.npy (M,)     int64
      cameras/<c>/tilt.npy       (M,)      float64 rad                                      (optional)
      cameras/<c>/T_base_camera.npy (M, 4, 4) float64 per-image extrinsics                  (optional)
      cameras/<c>/rgb/<m:06d>.png|jpg      (h, w, 3) uint8
      cameras/<c>/depth/<m:06d>.png        (h, w) uint16, value * depth_scale = metres, 0 = unknown
      truth/...                            simulator-only layers (marked ``truth`` in the manifest)
      derived/...                          results computed later; never part of the recording
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "SCHEMA_VERSION",
    "FORMAT_NAME",
    "MANIFEST",
    "ArraySpec",
    "FRAME_ARRAYS",
    "KEYFRAME_ARRAYS",
    "LIDAR_ARRAYS",
    "TRUTH_ARRAYS",
    "camera_array_specs",
    "image_path",
    "depth_path",
    "truth_holds_path",
    "truth_class_path",
    "read_npy_header",
    "UNITS",
    "FRAMES",
    "POSE_COLUMNS",
    "IMU_COLUMNS",
    "VELOCITY_COLUMNS",
    "GPS_COLUMNS",
    "LIDAR_COLUMNS",
]

SCHEMA_VERSION = 1
FORMAT_NAME = "terrainstudio.session"
MANIFEST = "manifest.json"
DERIVED_DIR = "derived"
TRUTH_DIR = "truth"

POSE_COLUMNS = ["x", "y", "z", "roll", "pitch", "yaw"]
IMU_COLUMNS = ["ax", "ay", "az", "wx", "wy", "wz"]
VELOCITY_COLUMNS = ["vx", "vy", "wz"]
GPS_COLUMNS = ["lat", "lon", "alt", "status", "std_h", "dt"]
LIDAR_COLUMNS = ["x", "y", "z", "intensity"]

UNITS = {
    "time": "ns (int64)",
    "length": "m",
    "angle": "rad",
    "linear_acceleration": "m/s^2",
    "angular_velocity": "rad/s",
    "velocity": "m/s (vx, vy), rad/s (wz)",
    "power": "W",
    "force": "N",
    "height": "m, float32, NaN = unknown",
    "depth_png": "uint16, value * depth_scale = m, 0 = unknown",
}

FRAMES = {
    "world": "map (z up, REP 103/105)",
    "body": "base_link (x forward, y left, z up)",
    "pose": "base_link in map: x, y, z, roll, pitch, yaw; R = Rz(yaw) Ry(pitch) Rx(roll)",
    "robot_centric_heightmap": "base_link at the keyframe, yaw-aligned and gravity-aligned; height 0 = base_link z; axis 0 = x, axis 1 = y",
    "world_heightmap": "map; axis 0 = x, axis 1 = y",
    "camera": "optical (x right, y down, z forward); T_base_camera maps camera points to base_link",
    "lidar": "base_link at the scan's frame",
    "imu": "base_link",
    "foot_force": "base_link",
    "foot_positions": "map",
}


@dataclass(frozen=True)
class ArraySpec:
    """One ``.npy`` file of the format.

    ``shape`` holds ints or symbols resolved from the manifest's counts: ``N`` frames, ``K``
    keyframes, ``H``/``W`` keyframe grid, ``C`` feature channels, ``J`` joints, ``F`` feet,
    ``S`` lidar scans, ``S+1``, ``P`` lidar points, ``M`` camera images, ``HW``/``WW`` world grid.
    """

    path: str
    dtype: str
    shape: tuple
    required: bool = False
    truth: bool = False
    description: str = ""


FRAME_ARRAYS: dict[str, ArraySpec] = {
    "t_ns": ArraySpec("frames/t_ns.npy", "int64", ("N",), True, description="timestamps, ns"),
    "pose": ArraySpec("frames/pose.npy", "float64", ("N", 6), True, description="x y z roll pitch yaw of base_link in map"),
    "odom": ArraySpec("frames/odom.npy", "float64", ("N", 6), description="odometry pose, same layout as pose"),
    "imu": ArraySpec("frames/imu.npy", "float64", ("N", 6), description="ax ay az [m/s^2] wx wy wz [rad/s] in base_link"),
    "joints": ArraySpec("frames/joints.npy", "float64", ("N", "J"), description="joint angles, rad"),
    "flipper_mode": ArraySpec("frames/flipper_mode.npy", "int32", ("N",), description="index into flipper_mode_names"),
    "velocity": ArraySpec("frames/velocity.npy", "float64", ("N", 3), description="vx vy [m/s] wz [rad/s] in base_link"),
    "power": ArraySpec("frames/power.npy", "float64", ("N",), description="electrical / mechanical power, W"),
    "foot_force": ArraySpec("frames/foot_force.npy", "float64", ("N", "F", 3), description="force per foot, N, base_link"),
    "foot_contact": ArraySpec("frames/foot_contact.npy", "bool", ("N", "F"), description="foot in stance"),
    "foot_positions": ArraySpec("frames/foot_positions.npy", "float64", ("N", "F", 3), description="foot positions in map, m"),
    "gps": ArraySpec("frames/gps.npy", "float64", ("N", 6), description="GNSS fix nearest the frame: lat, lon [deg WGS84], alt [m], NavSatStatus (-1 no fix), horizontal std [m], fix time - frame time [s]; NaN without a fix"),
}

KEYFRAME_ARRAYS: dict[str, ArraySpec] = {
    "frame_index": ArraySpec("keyframes/frame_index.npy", "int64", ("K",), description="frame number of each keyframe"),
    "sparse": ArraySpec("keyframes/sparse.npy", "float32", ("K", "H", "W"), description="robot-centric sparse input heights"),
    "ground_truth": ArraySpec("keyframes/ground_truth.npy", "float32", ("K", "H", "W"), description="robot-centric dense ground truth heights"),
    "features": ArraySpec("keyframes/features.npy", "float32", ("K", "C", "H", "W"), description="visual feature channels"),
}

LIDAR_ARRAYS: dict[str, ArraySpec] = {
    "frame_index": ArraySpec("lidar/frame_index.npy", "int64", ("S",), description="frame number of each scan"),
    "offsets": ArraySpec("lidar/offsets.npy", "int64", ("S+1",), description="scan s = points[offsets[s]:offsets[s+1]]"),
    "points": ArraySpec("lidar/points.npy", "float32", ("P", 4), description="x y z [m] in base_link, intensity"),
}

TRUTH_ARRAYS: dict[str, ArraySpec] = {
    "frame_class": ArraySpec("truth/frame_class.npy", "int16", ("N",), truth=True, description="terrain class under the robot per frame"),
    "keyframes_support": ArraySpec("truth/keyframes_support.npy", "float32", ("K", "H", "W"), truth=True, description="robot-centric true rigid support height"),
    "keyframes_class": ArraySpec("truth/keyframes_class.npy", "int16", ("K", "H", "W"), truth=True, description="robot-centric terrain class per cell"),
    "world_support": ArraySpec("truth/world_support.npy", "float32", ("HW", "WW"), truth=True, description="world true rigid support height"),
    "world_class": ArraySpec("truth/world_class.npy", "int16", ("HW", "WW"), truth=True, description="world terrain class per cell"),
    "frame_pose": ArraySpec("truth/frame_pose.npy", "float64", ("N", 6), truth=True, description="true (noise-free) x y z roll pitch yaw of base_link in map"),
}


def camera_array_specs(camera: str) -> dict[str, ArraySpec]:
    """The ``.npy`` files of one camera."""
    base = f"cameras/{camera}"
    return {
        "frame_index": ArraySpec(f"{base}/frame_index.npy", "int64", ("M",), True, description="frame number of each image"),
        "tilt": ArraySpec(f"{base}/tilt.npy", "float64", ("M",), description="elevation of the optical axis above the horizontal, rad"),
        "T_base_camera": ArraySpec(f"{base}/T_base_camera.npy", "float64", ("M", 4, 4), description="per-image camera-to-base_link transform"),
    }


def image_path(camera: str, m: int, fmt: str = "png") -> str:
    return f"cameras/{camera}/rgb/{m:06d}.{fmt}"


def depth_path(camera: str, m: int) -> str:
    return f"cameras/{camera}/depth/{m:06d}.png"


def truth_holds_path(camera: str, m: int) -> str:
    return f"truth/cameras/{camera}/holds/{m:06d}.png"


def truth_class_path(camera: str, m: int) -> str:
    return f"truth/cameras/{camera}/class/{m:06d}.png"


def read_npy_header(path: Path) -> tuple[np.dtype, tuple, bool, int]:
    """``(dtype, shape, fortran_order, data_offset)`` of a ``.npy`` file, reading only its header.

    Raises:
        ValueError: the file is not a valid ``.npy`` file (message names the file).
    """
    with open(path, "rb") as f:
        try:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise ValueError(f"unsupported .npy version {version}")
        except (ValueError, SyntaxError, EOFError) as exc:
            raise ValueError(f"{path}: not a valid .npy file ({exc})") from None
        offset = f.tell()
    return np.dtype(dtype), tuple(shape), bool(fortran), offset


def npy_header_bytes(dtype, shape: tuple, total: int = 128) -> bytes:
    """A version 1.0 ``.npy`` header of exactly ``total`` bytes (for files written incrementally)."""
    d = {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False, "shape": tuple(int(s) for s in shape)}
    text = repr(d)
    ast.literal_eval(text)  # sanity
    n = total - 10 - 1
    if len(text) > n:
        raise ValueError(f"shape {shape}: header does not fit in {total} bytes")
    text = text.ljust(n) + "\n"
    return b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text.encode("latin1")
