"""``SessionWriter``: write one run in session format v1, atomically.

Example:
    >>> with SessionWriter(tmp, "run1", robot="tracked_flippers") as w:   # doctest: +SKIP
    ...     w.set_frames(t_ns, pose, imu=imu)
    ...     w.add_keyframe(0, sparse_hm, gt_hm)
    >>> w.path                                                           # doctest: +SKIP
    PosixPath('.../run1')

Everything goes to a hidden temporary sibling folder ``.<name>.tmp-<pid>-<hex>``; ``close()``
writes the manifest, validates the folder and only then renames it to ``<out_dir>/<name>``. An
exception inside the ``with`` block (or a failed validation) removes the temporary folder, so a
half-written run never looks like a session.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from . import format as F
from .errors import SessionError

__all__ = ["SessionWriter"]


def _as(arr, dtype, name: str, shape: tuple | None = None, integer: bool = False) -> np.ndarray:
    """``arr`` as a C-contiguous array of ``dtype``; ``shape`` entries of ``None`` match anything."""
    a = np.asarray(arr)
    if shape is not None:
        if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
            want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
            raise ValueError(f"{name}: expected shape {want}, found {a.shape}")
    if integer and a.size and not np.issubdtype(a.dtype, np.integer) and not np.issubdtype(a.dtype, np.bool_):
        if not np.all(np.isfinite(a)) or not np.all(a == np.round(a)):
            raise ValueError(f"{name}: expected integer values, found dtype {a.dtype} with non-integer values")
    return np.ascontiguousarray(a, dtype=dtype)


class _NpyAppender:
    """Stream equal-shaped blocks into a ``.npy`` file whose header is fixed up on ``finish``."""

    HEADER = 128

    def __init__(self, path: Path, dtype, item_shape: tuple):
        self.path = path
        self.dtype = np.dtype(dtype)
        self.item_shape = tuple(item_shape)
        self.count = 0
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(path, "wb")
        self._f.write(b"\0" * self.HEADER)

    def append(self, block: np.ndarray) -> None:
        """``block: (n, *item_shape)``."""
        block = np.ascontiguousarray(block, self.dtype)
        assert block.shape[1:] == self.item_shape, (block.shape, self.item_shape)
        self._f.write(block.tobytes())
        self.count += block.shape[0]

    def finish(self) -> tuple:
        shape = (self.count, *self.item_shape)
        self._f.seek(0)
        self._f.write(F.npy_header_bytes(self.dtype, shape, self.HEADER))
        self._f.close()
        return shape

    def abort(self) -> None:
        if not self._f.closed:
            self._f.close()


def _check_name(name: str, what: str) -> str:
    if not isinstance(name, str) or not name or name.startswith(".") or "/" in name or "\\" in name or name in ("..",):
        raise ValueError(f"{what}: expected a plain folder name (no '/', not starting with '.'), found {name!r}")
    return name


def _grid_of(hm, what: str) -> dict:
    return {
        "shape": [int(s) for s in hm.shape],
        "resolution": float(hm.resolution),
        "center": [float(hm.center[0]), float(hm.center[1])],
        "frame": str(hm.frame),
    }


def _rigid(T, name: str) -> np.ndarray:
    T = _as(T, np.float64, name, (4, 4))
    R = T[:3, :3]
    if not np.all(np.isfinite(T)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or abs(np.linalg.det(R) - 1) > 1e-5 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{name}: expected a rigid transform (4, 4) with a rotation block and last row [0 0 0 1], found {T.tolist()}")
    return T


class SessionWriter:
    """Write a session (format v1) into ``<out_dir>/<name>``; a context manager.

    Args:
        out_dir: folder the session folder is created in.
        name: the session's folder name and display name.
        robot: robot model name (``terrainstudio.robots.list_robots()``) or a path to a robot YAML.
        robot_params: extra robot parameters stored in the manifest (e.g. ``{"spacing": 0.05}``).
        description: free text.
        overwrite: replace an existing ``<out_dir>/<name>`` (atomically, on ``close``).
        validate: validate before the final rename (default; raises :class:`SessionError`).
    """

    def __init__(
        self,
        out_dir,
        name: str,
        robot: str,
        robot_params: dict | None = None,
        description: str = "",
        overwrite: bool = False,
        validate: bool = True,
    ):
        self.out_dir = Path(out_dir)
        self.name = _check_name(name, "name")
        if not isinstance(robot, str) or not robot:
            raise ValueError(f"robot: expected a robot model name, found {robot!r}")
        self.final_path = self.out_dir / self.name
        if self.final_path.exists() and not overwrite:
            raise FileExistsError(f"{self.final_path}: expected a new session folder, found an existing one (pass overwrite=True)")
        self.overwrite = overwrite
        self._validate = validate
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.tmp_path = self.out_dir / f".{self.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.tmp_path.mkdir()
        self.path: Path | None = None
        self._closed = False
        self._files: dict[str, dict] = {}
        self.manifest: dict[str, Any] = {
            "format": F.FORMAT_NAME,
            "schema_version": F.SCHEMA_VERSION,
            "name": self.name,
            "description": str(description),
            "robot": {"name": robot, "params": dict(robot_params or {})},
            "units": dict(F.UNITS),
            "frames": dict(F.FRAMES),
            "channels": {
                "pose": F.POSE_COLUMNS,
                "odom": F.POSE_COLUMNS,
                "imu": F.IMU_COLUMNS,
                "velocity": F.VELOCITY_COLUMNS,
                "joint_names": [],
                "flipper_mode_names": [],
                "foot_names": [],
            },
        }
        self._n_frames: int | None = None
        self._t_ns: np.ndarray | None = None
        # keyframes
        self._kf_index: list[int] = []
        self._kf_grid: dict | None = None
        self._kf_app: dict[str, _NpyAppender] = {}
        self._kf_optional: dict[str, bool] = {}
        self._feature_names: list[str] | None = None
        # lidar
        self._lidar_index: list[int] = []
        self._lidar_offsets: list[int] = [0]
        self._lidar_app: _NpyAppender | None = None
        self._lidar_meta: dict = {}
        # cameras
        self._cameras: dict[str, dict] = {}
        self._cam_images: dict[str, dict] = {}
        # truth
        self._truth: dict[str, Any] = {"class_names": None, "frame_class_names": None, "world": None}

    # ------------------------------------------------------------------ context manager
    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
            return
        if not self._closed:
            self.close()

    def abort(self) -> None:
        """Drop everything written so far (the temporary folder)."""
        for app in list(self._kf_app.values()) + ([self._lidar_app] if self._lidar_app else []):
            app.abort()
        shutil.rmtree(self.tmp_path, ignore_errors=True)
        self._closed = True

    # ------------------------------------------------------------------ helpers
    def _save(self, spec: F.ArraySpec, arr: np.ndarray, relpath: str | None = None) -> None:
        rel = relpath or spec.path
        p = self.tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        arr = np.ascontiguousarray(arr, spec.dtype)
        np.save(p, arr, allow_pickle=False)
        self._files[rel] = {"dtype": str(arr.dtype), "shape": list(arr.shape), "truth": spec.truth}

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"SessionWriter({self.name!r}): expected an open writer, found it closed")

    def _check_frame_index(self, k, what: str) -> int:
        if isinstance(k, (bool, np.bool_)) or not isinstance(k, (int, np.integer)):
            raise ValueError(f"{what}: expected an int frame number, found {k!r}")
        k = int(k)
        if k < 0 or (self._n_frames is not None and k >= self._n_frames):
            raise ValueError(f"{what}: expected a frame number in [0, {self._n_frames}), found {k}")
        return k

    # ------------------------------------------------------------------ frames
    def set_frames(
        self,
        t_ns,
        pose,
        odom=None,
        imu=None,
        joints=None,
        joint_names: list[str] | None = None,
        flipper_mode=None,
        mode_names: list[str] | None = None,
        velocity=None,
        power=None,
        foot_force=None,
        foot_contact=None,
        foot_names: list[str] | None = None,
        foot_positions=None,
        gps=None,
    ) -> None:
        """Per-frame arrays (all indexed by frame number ``k = 0 .. N-1``).

        Args:
            t_ns: ``(N,)`` int64 ns, strictly increasing.
            pose: ``(N, 6)`` x, y, z, roll, pitch, yaw of base_link in map (as a SLAM would give).
            odom: ``(N, 6)`` odometry pose, same layout.
            imu: ``(N, 6)`` ax, ay, az [m/s^2], wx, wy, wz [rad/s] in base_link.
            joints: ``(N, J)`` joint angles [rad], with ``joint_names`` (J names).
            flipper_mode: ``(N,)`` int index into ``mode_names``.
            velocity: ``(N, 3)`` vx, vy [m/s], wz [rad/s] in base_link.
            gps: ``(N, 6)`` GNSS fix per frame: lat, lon [deg], alt [m], status, horizontal std [m],
                fix time - frame time [s] (NaN rows without a fix).
            power: ``(N,)`` W.
            foot_force: ``(N, F, 3)`` N in base_link; foot_contact ``(N, F)`` bool;
                foot_positions ``(N, F, 3)`` m in map; ``foot_names`` (F names).
        """
        self._check_open()
        if self._n_frames is not None:
            raise ValueError("set_frames: expected one call per session, found a second call")
        t = _as(t_ns, np.int64, "t_ns", (None,), integer=True)
        N = t.shape[0]
        if N == 0:
            raise ValueError("t_ns: expected at least one frame, found 0")
        d = np.diff(t)
        if np.any(d <= 0):
            bad = int(np.argmax(d <= 0))
            raise ValueError(f"t_ns: expected strictly increasing timestamps, found t_ns[{bad + 1}]={t[bad + 1]} <= t_ns[{bad}]={t[bad]}")
        pose = _as(pose, np.float64, "pose", (N, 6))
        if not np.all(np.isfinite(pose)):
            raise ValueError(f"pose: expected finite values, found {int((~np.isfinite(pose)).any(1).sum())} rows with NaN/inf")
        self._n_frames = N
        self._t_ns = t
        self._save(F.FRAME_ARRAYS["t_ns"], t)
        self._save(F.FRAME_ARRAYS["pose"], pose)
        ch = self.manifest["channels"]
        if odom is not None:
            self._save(F.FRAME_ARRAYS["odom"], _as(odom, np.float64, "odom", (N, 6)))
        if imu is not None:
            self._save(F.FRAME_ARRAYS["imu"], _as(imu, np.float64, "imu", (N, 6)))
        if joints is not None:
            j = _as(joints, np.float64, "joints", (N, None))
            names = list(joint_names) if joint_names is not None else [f"joint_{i}" for i in range(j.shape[1])]
            if len(names) != j.shape[1]:
                raise ValueError(f"joint_names: expected {j.shape[1]} names (joints has {j.shape[1]} columns), found {len(names)}")
            ch["joint_names"] = [str(n) for n in names]
            self._save(F.FRAME_ARRAYS["joints"], j)
        if flipper_mode is not None:
            fm = _as(flipper_mode, np.int32, "flipper_mode", (N,), integer=True)
            names = list(mode_names) if mode_names is not None else [f"mode_{i}" for i in range(int(fm.max()) + 1)]
            if fm.min() < 0 or fm.max() >= len(names):
                raise ValueError(f"flipper_mode: expected indices in [0, {len(names)}) of mode_names, found range [{fm.min()}, {fm.max()}]")
            ch["flipper_mode_names"] = [str(n) for n in names]
            self._save(F.FRAME_ARRAYS["flipper_mode"], fm)
        if velocity is not None:
            self._save(F.FRAME_ARRAYS["velocity"], _as(velocity, np.float64, "velocity", (N, 3)))
        if power is not None:
            self._save(F.FRAME_ARRAYS["power"], _as(power, np.float64, "power", (N,)))
        if gps is not None:
            self._save(F.FRAME_ARRAYS["gps"], _as(gps, np.float64, "gps", (N, 6)))
            self.manifest["channels"]["gps"] = F.GPS_COLUMNS
        n_feet = None
        for key, arr, shp, dt in (
            ("foot_force", foot_force, (N, None, 3), np.float64),
            ("foot_contact", foot_contact, (N, None), np.bool_),
            ("foot_positions", foot_positions, (N, None, 3), np.float64),
        ):
            if arr is None:
                continue
            a = _as(arr, dt, key, shp)
            if n_feet is not None and a.shape[1] != n_feet:
                raise ValueError(f"{key}: expected {n_feet} feet like the other foot arrays, found {a.shape[1]}")
            n_feet = a.shape[1]
            self._save(F.FRAME_ARRAYS[key], a)
        if n_feet is not None:
            names = list(foot_names) if foot_names is not None else [f"foot_{i}" for i in range(n_feet)]
            if len(names) != n_feet:
                raise ValueError(f"foot_names: expected {n_feet} names, found {len(names)}")
            ch["foot_names"] = [str(n) for n in names]

    # ------------------------------------------------------------------ keyframes
    def add_keyframe(
        self,
        frame_index: int,
        sparse,
        ground_truth,
        features=None,
        truth_support=None,
        truth_class=None,
        feature_names: list[str] | None = None,
    ) -> int:
        """One keyframe: robot-centric maps at frame ``frame_index`` (strictly increasing).

        Args:
            sparse: robot-centric :class:`~terrainstudio.core.Heightmap` (``frame="base_link"``),
                the sparse input from measurements up to the frame's time (NaN unknown).
            ground_truth: robot-centric dense ground truth on the same grid.
            features: ``(C, H, W)`` visual feature channels (optional; all keyframes or none).
            truth_support: robot-centric true rigid support heightmap (simulator; optional).
            truth_class: ``(H, W)`` int terrain class per cell (simulator; optional).
            feature_names: names of the C channels (first keyframe only).

        Returns:
            the keyframe's position ``kf`` in the stacks.
        """
        self._check_open()
        k = self._check_frame_index(frame_index, "frame_index")
        if self._kf_index and k <= self._kf_index[-1]:
            raise ValueError(f"frame_index: expected keyframes in strictly increasing frame order, found {k} after {self._kf_index[-1]}")
        for nm, hm in (("sparse", sparse), ("ground_truth", ground_truth), ("truth_support", truth_support)):
            if hm is None:
                continue
            if not hasattr(hm, "layers") or "elevation" not in hm.layers:
                raise ValueError(f"{nm}: expected a Heightmap, found {type(hm).__name__}")
            if hm.frame != "base_link":
                raise ValueError(f"{nm}: expected a robot-centric Heightmap (frame 'base_link'), found frame {hm.frame!r}")
        grid = _grid_of(sparse, "sparse")
        H, W = grid["shape"]
        if self._kf_grid is None:
            self._kf_grid = grid
            root = self.tmp_path
            self._kf_app["sparse"] = _NpyAppender(root / F.KEYFRAME_ARRAYS["sparse"].path, np.float32, (H, W))
            self._kf_app["ground_truth"] = _NpyAppender(root / F.KEYFRAME_ARRAYS["ground_truth"].path, np.float32, (H, W))
            self._kf_optional = {"features": features is not None, "truth_support": truth_support is not None, "truth_class": truth_class is not None}
            if features is not None:
                fe = np.asarray(features)
                if fe.ndim != 3:
                    raise ValueError(f"features: expected shape (C, {H}, {W}), found {fe.shape}")
                C = fe.shape[0]
                self._feature_names = [str(n) for n in feature_names] if feature_names is not None else [f"feature_{i}" for i in range(C)]
                if len(self._feature_names) != C:
                    raise ValueError(f"feature_names: expected {C} names, found {len(self._feature_names)}")
                self._kf_app["features"] = _NpyAppender(root / F.KEYFRAME_ARRAYS["features"].path, np.float32, (C, H, W))
            if truth_support is not None:
                self._kf_app["truth_support"] = _NpyAppender(root / F.TRUTH_ARRAYS["keyframes_support"].path, np.float32, (H, W))
            if truth_class is not None:
                self._kf_app["truth_class"] = _NpyAppender(root / F.TRUTH_ARRAYS["keyframes_class"].path, np.int16, (H, W))
        else:
            for nm, hm in (("sparse", sparse),):
                g = _grid_of(hm, nm)
                if g != self._kf_grid:
                    raise ValueError(f"{nm}: expected the keyframe grid {self._kf_grid} of the first keyframe, found {g}")
            for nm, val in (("features", features), ("truth_support", truth_support), ("truth_class", truth_class)):
                if (val is not None) != self._kf_optional[nm]:
                    want = "given" if self._kf_optional[nm] else "None"
                    raise ValueError(f"{nm}: expected {want} for every keyframe (as for the first one), found {'None' if val is None else 'a value'} at frame {k}")
        for nm, hm in (("ground_truth", ground_truth), ("truth_support", truth_support)):
            if hm is not None and _grid_of(hm, nm) != self._kf_grid:
                raise ValueError(f"{nm}: expected the keyframe grid {self._kf_grid}, found {_grid_of(hm, nm)}")
        self._kf_app["sparse"].append(_as(sparse.elevation, np.float32, "sparse.elevation", (H, W))[None])
        self._kf_app["ground_truth"].append(_as(ground_truth.elevation, np.float32, "ground_truth.elevation", (H, W))[None])
        if features is not None:
            C = self._kf_app["features"].item_shape[0]
            self._kf_app["features"].append(_as(features, np.float32, "features", (C, H, W))[None])
        if truth_support is not None:
            self._kf_app["truth_support"].append(_as(truth_support.elevation, np.float32, "truth_support.elevation", (H, W))[None])
        if truth_class is not None:
            self._kf_app["truth_class"].append(_as(truth_class, np.int16, "truth_class", (H, W), integer=True)[None])
        self._kf_index.append(k)
        return len(self._kf_index) - 1

    # ------------------------------------------------------------------ lidar
    def add_lidar_scan(self, frame_index: int, points) -> int:
        """One lidar scan ``points: (P, 4)`` float32 x, y, z [m] in base_link at that frame, intensity.

        ``(P, 3)`` is accepted (intensity stored as NaN). Frame numbers strictly increase.
        Returns the scan's index ``s``.
        """
        self._check_open()
        k = self._check_frame_index(frame_index, "frame_index")
        if self._lidar_index and k <= self._lidar_index[-1]:
            raise ValueError(f"frame_index: expected lidar scans in strictly increasing frame order, found {k} after {self._lidar_index[-1]}")
        p = np.asarray(points, np.float32)
        if p.ndim != 2 or p.shape[1] not in (3, 4):
            raise ValueError(f"points: expected shape (P, 4) [x, y, z, intensity], found {p.shape}")
        if p.shape[1] == 3:
            p = np.concatenate([p, np.full((p.shape[0], 1), np.nan, np.float32)], 1)
        if not np.all(np.isfinite(p[:, :3])):
            raise ValueError(f"points: expected finite x, y, z, found {int((~np.isfinite(p[:, :3])).any(1).sum())} points with NaN/inf")
        if self._lidar_app is None:
            self._lidar_app = _NpyAppender(self.tmp_path / F.LIDAR_ARRAYS["points"].path, np.float32, (4,))
        self._lidar_app.append(p)
        self._lidar_index.append(k)
        self._lidar_offsets.append(self._lidar_offsets[-1] + p.shape[0])
        return len(self._lidar_index) - 1

    def set_lidar_info(self, **info) -> None:
        """Free-form lidar description for the manifest (model, rate_hz, range_m, ...)."""
        self._lidar_meta.update(info)

    # ------------------------------------------------------------------ cameras
    def add_camera(self, name: str, K, width: int, height: int, T_base_camera, depth_scale: float = 0.001, rgb_format: str = "png", jpeg_quality: int = 95) -> None:
        """Declare a pinhole camera.

        Args:
            K: ``(3, 3)`` intrinsics (pixels) for images of ``width x height``.
            T_base_camera: ``(4, 4)`` maps optical-frame points to base_link (default extrinsics;
                ``add_image`` may give per-image ones for a moving camera).
            depth_scale: metres per unit of the 16-bit depth PNG (0.001 = millimetres).
            rgb_format: ``"png"`` or ``"jpg"``.
        """
        self._check_open()
        _check_name(name, "camera name")
        if name in self._cameras:
            raise ValueError(f"camera name: expected a new camera, found {name!r} already added")
        K = _as(K, np.float64, "K", (3, 3))
        if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
            raise ValueError(f"K: expected pinhole intrinsics [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, found {K.tolist()}")
        if int(width) <= 0 or int(height) <= 0:
            raise ValueError(f"width, height: expected positive image size, found {width} x {height}")
        if rgb_format not in ("png", "jpg"):
            raise ValueError(f"rgb_format: expected 'png' or 'jpg', found {rgb_format!r}")
        if not (np.isfinite(depth_scale) and depth_scale > 0):
            raise ValueError(f"depth_scale: expected a positive number of metres per unit, found {depth_scale}")
        self._cameras[name] = {
            "K": K.tolist(),
            "width": int(width),
            "height": int(height),
            "T_base_camera": _rigid(T_base_camera, "T_base_camera").tolist(),
            "depth_scale": float(depth_scale),
            "rgb_format": rgb_format,
            "model": "pinhole",
            "frame": "optical (x right, y down, z forward)",
        }
        self._cam_images[name] = {"frame_index": [], "tilt": [], "T": [], "jpeg_quality": int(jpeg_quality), "has": None}

    def add_image(self, camera: str, frame_index: int, rgb, depth=None, tilt: float | None = None, truth_holds=None, truth_class=None, T_base_camera=None) -> int:
        """One camera image at frame ``frame_index`` (non-decreasing per camera).

        Args:
            rgb: ``(h, w, 3)`` uint8 with ``(h, w) == (height, width)`` of the camera.
            depth: ``(h, w)`` float32 metres, NaN (or <= 0) = unknown; stored as 16-bit PNG.
            tilt: elevation of the optical axis above the horizontal [rad] (doc 004's camera tilt).
            truth_holds: ``(h, w)`` uint8 hold class map (0 none, 1 foot, 2 hand, 3 both) (truth).
            truth_class: ``(h, w)`` uint8 terrain class per pixel (truth).
            T_base_camera: ``(4, 4)`` extrinsics of this image (a moving camera).
        Optional values are all-or-none per camera (decided by the first image).

        Returns:
            the image's index ``m`` for this camera.
        """
        import cv2

        self._check_open()
        if camera not in self._cameras:
            raise ValueError(f"camera: expected one of {sorted(self._cameras)} (add_camera first), found {camera!r}")
        cam, st = self._cameras[camera], self._cam_images[camera]
        k = self._check_frame_index(frame_index, "frame_index")
        if st["frame_index"] and k < st["frame_index"][-1]:
            raise ValueError(f"frame_index: expected images in non-decreasing frame order, found {k} after {st['frame_index'][-1]}")
        h, w = cam["height"], cam["width"]
        has = {"depth": depth is not None, "tilt": tilt is not None, "truth_holds": truth_holds is not None, "truth_class": truth_class is not None, "T": T_base_camera is not None}
        if st["has"] is not None and has != st["has"]:
            diff = [n for n in has if has[n] != st["has"][n]]
            raise ValueError(f"{diff[0]}: expected {'a value' if st['has'][diff[0]] else 'None'} for every image of camera {camera!r} (as for the first), found {'a value' if has[diff[0]] else 'None'}")
        # check everything before writing anything
        rgb = np.asarray(rgb)
        if rgb.shape != (h, w, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"rgb: expected ({h}, {w}, 3) uint8 for camera {camera!r}, found {rgb.shape} {rgb.dtype}")
        if depth is not None:
            d = np.asarray(depth, np.float32)
            if d.shape != (h, w):
                raise ValueError(f"depth: expected ({h}, {w}) for camera {camera!r}, found {d.shape}")
        masks = []
        for key, arr, rel in (("truth_holds", truth_holds, "holds"), ("truth_class", truth_class, "class")):
            if arr is not None:
                masks.append((rel, _as(arr, np.uint8, key, (h, w), integer=True)))
        if tilt is not None and not np.isfinite(tilt):
            raise ValueError(f"tilt: expected a finite angle in rad, found {tilt}")
        Tm = _rigid(T_base_camera, "T_base_camera") if T_base_camera is not None else None
        m = len(st["frame_index"])
        root = self.tmp_path
        p = root / F.image_path(camera, m, cam["rgb_format"])
        p.parent.mkdir(parents=True, exist_ok=True)
        bgr = np.ascontiguousarray(rgb[..., ::-1])
        params = [cv2.IMWRITE_JPEG_QUALITY, st["jpeg_quality"]] if cam["rgb_format"] == "jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
        if not cv2.imwrite(str(p), bgr, params):
            raise OSError(f"{p}: could not write the image")
        if depth is not None:
            units = np.where(np.isfinite(d) & (d > 0), np.round(np.nan_to_num(d, nan=0.0) / cam["depth_scale"]), 0)
            units = np.clip(units, 0, 65535).astype(np.uint16)
            dp = root / F.depth_path(camera, m)
            dp.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(dp), units, [cv2.IMWRITE_PNG_COMPRESSION, 3])
        for rel, a in masks:
            tp = root / (F.truth_holds_path(camera, m) if rel == "holds" else F.truth_class_path(camera, m))
            tp.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(tp), a, [cv2.IMWRITE_PNG_COMPRESSION, 3])
        if tilt is not None:
            st["tilt"].append(float(tilt))
        if Tm is not None:
            st["T"].append(Tm)
        st["has"] = has
        st["frame_index"].append(k)
        return m

    # ------------------------------------------------------------------ truth
    def _set_class_names(self, names, key: str) -> None:
        if names is None:
            return
        names = [str(n) for n in names]
        old = self._truth["class_names"]
        if old is not None and old != names:
            raise ValueError(f"{key}: expected the class names given before {old}, found {names}")
        self._truth["class_names"] = names

    def set_world_truth(self, support=None, class_map=None, class_names: list[str] | None = None) -> None:
        """World truth layers (simulator only), on one map-frame grid.

        Args:
            support: world :class:`Heightmap` of the true rigid support (``elevation`` layer).
            class_map: ``(H, W)`` int terrain class per cell on the support's grid, or a
                Heightmap with a ``label`` / ``class`` layer (or int ``elevation``).
            class_names: names of the class ids.
        """
        self._check_open()
        grid = None
        if support is not None:
            if not hasattr(support, "layers"):
                raise ValueError(f"support: expected a Heightmap, found {type(support).__name__}")
            grid = _grid_of(support, "support")
            self._save(F.TRUTH_ARRAYS["world_support"], support.elevation)
        if class_map is not None:
            if hasattr(class_map, "layers"):
                g = _grid_of(class_map, "class_map")
                if grid is not None and g != grid:
                    raise ValueError(f"class_map: expected the support's grid {grid}, found {g}")
                grid = g
                layer = next((n for n in ("label", "class", "material") if n in class_map.layers), "elevation")
                arr = class_map.layers[layer]
            else:
                arr = np.asarray(class_map)
                if grid is None:
                    raise ValueError("class_map: expected a Heightmap (its grid) when no support is given, found a bare array")
            arr = _as(arr, np.int16, "class_map", tuple(grid["shape"]), integer=True)
            self._save(F.TRUTH_ARRAYS["world_class"], arr)
        if grid is not None:
            self._truth["world"] = grid
        self._set_class_names(class_names, "class_names")

    def set_frame_truth_class(self, classes, class_names: list[str] | None = None) -> None:
        """``classes: (N,)`` int terrain class under the robot per frame (truth)."""
        self._check_open()
        if self._n_frames is None:
            raise ValueError("set_frame_truth_class: expected set_frames to be called first, found no frames")
        c = _as(classes, np.int16, "classes", (self._n_frames,), integer=True)
        self._save(F.TRUTH_ARRAYS["frame_class"], c)
        self._set_class_names(class_names, "class_names")

    def set_truth_poses(self, pose) -> None:
        """``pose: (N, 6)`` float64 true (noise-free) x, y, z, roll, pitch, yaw of base_link in map
        per frame (truth: ``truth/frame_pose.npy``; ``frames/pose.npy`` stays the recorded,
        SLAM-like estimate)."""
        self._check_open()
        if self._n_frames is None:
            raise ValueError("set_truth_poses: expected set_frames to be called first, found no frames")
        a = _as(pose, np.float64, "pose", (self._n_frames, 6))
        if not np.isfinite(a).all():
            bad = ~np.isfinite(a).all(1)
            raise ValueError(f"pose: expected finite true poses, found {int(bad.sum())} frames with NaN/inf, first at frame {int(np.argmax(bad))}")
        self._save(F.TRUTH_ARRAYS["frame_pose"], a)

    # ------------------------------------------------------------------ close
    def close(self) -> Path:
        """Finish the files, write the manifest, validate and atomically rename; returns the path."""
        if self._closed:
            if self.path is None:
                raise ValueError(f"SessionWriter({self.name!r}): expected an open writer, found it aborted")
            return self.path
        try:
            self._finish()
        except BaseException:
            self.abort()
            raise
        if self._validate:
            from .validate import validate_session

            problems = validate_session(self.tmp_path, check_images=True)
            errors = [p for p in problems if p.severity == "error"]
            if errors:
                self.abort()
                raise SessionError(self.final_path, errors)
        trash = None
        if self.final_path.exists():
            if not self.overwrite:
                self.abort()
                raise FileExistsError(f"{self.final_path}: expected a new session folder, found one created meanwhile")
            trash = self.out_dir / f".{self.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(self.final_path, trash)
        os.replace(self.tmp_path, self.final_path)
        if trash is not None:
            shutil.rmtree(trash, ignore_errors=True)
        self._closed = True
        self.path = self.final_path
        return self.path

    def _finish(self) -> None:
        if self._n_frames is None:
            raise ValueError("set_frames: expected per-frame arrays (call set_frames before close), found none")
        m = self.manifest
        N = self._n_frames
        K = len(self._kf_index)
        # keyframes
        kf_meta = None
        if K:
            self._save(F.KEYFRAME_ARRAYS["frame_index"], np.asarray(self._kf_index, np.int64))
            names = {"sparse": F.KEYFRAME_ARRAYS["sparse"], "ground_truth": F.KEYFRAME_ARRAYS["ground_truth"], "features": F.KEYFRAME_ARRAYS["features"], "truth_support": F.TRUTH_ARRAYS["keyframes_support"], "truth_class": F.TRUTH_ARRAYS["keyframes_class"]}
            for key, app in self._kf_app.items():
                shape = app.finish()
                spec = names[key]
                self._files[spec.path] = {"dtype": str(app.dtype), "shape": list(shape), "truth": spec.truth}
            kf_meta = dict(self._kf_grid)
            kf_meta["feature_names"] = self._feature_names or []
            kf_meta["layers"] = ["sparse", "ground_truth"] + (["features"] if self._feature_names else [])
        m["keyframes"] = kf_meta
        # lidar
        S = len(self._lidar_index)
        P = self._lidar_offsets[-1]
        lidar_meta = None
        if S:
            self._save(F.LIDAR_ARRAYS["frame_index"], np.asarray(self._lidar_index, np.int64))
            self._save(F.LIDAR_ARRAYS["offsets"], np.asarray(self._lidar_offsets, np.int64))
            shape = self._lidar_app.finish()
            self._files[F.LIDAR_ARRAYS["points"].path] = {"dtype": "float32", "shape": list(shape), "truth": False}
            lidar_meta = {"frame": "base_link", "columns": F.LIDAR_COLUMNS, **self._lidar_meta}
        # cameras
        cams = {}
        truth_cams = {}
        for name, cam in self._cameras.items():
            st = self._cam_images[name]
            M = len(st["frame_index"])
            specs = F.camera_array_specs(name)
            self._save(specs["frame_index"], np.asarray(st["frame_index"], np.int64))
            has = st["has"] or {"depth": False, "tilt": False, "truth_holds": False, "truth_class": False, "T": False}
            if has["tilt"]:
                self._save(specs["tilt"], np.asarray(st["tilt"], np.float64))
            if has["T"]:
                self._save(specs["T_base_camera"], np.asarray(st["T"], np.float64).reshape(M, 4, 4))
            cams[name] = {**cam, "n_images": M, "depth": bool(has["depth"]), "tilt": bool(has["tilt"]), "per_image_extrinsics": bool(has["T"])}
            if has["truth_holds"] or has["truth_class"]:
                truth_cams[name] = {"holds": bool(has["truth_holds"]), "class": bool(has["truth_class"])}
        m["sensors"] = {"lidar": lidar_meta, "cameras": cams}
        t = self._t_ns
        m["time"] = {"start_ns": int(t[0]), "end_ns": int(t[-1]), "duration_s": float((t[-1] - t[0]) * 1e-9)}
        m["counts"] = {
            "frames": N,
            "keyframes": K,
            "lidar_scans": S,
            "lidar_points": int(P),
            "images": {n: c["n_images"] for n, c in cams.items()},
        }
        truth_files = sorted(f for f, v in self._files.items() if v["truth"])
        if truth_cams:
            truth_files += [f"truth/cameras/{n}/" for n in truth_cams]
        m["truth"] = {
            "present": bool(truth_files),
            "note": "layers only a simulator can know; never use them as model inputs",
            "class_names": self._truth["class_names"] or [],
            "world": self._truth["world"],
            "cameras": truth_cams,
            "files": truth_files,
        }
        m["derived_dir"] = F.DERIVED_DIR
        m["files"] = {k: self._files[k] for k in sorted(self._files)}
        with open(self.tmp_path / F.MANIFEST, "w") as f:
            json.dump(m, f, indent=1, sort_keys=False)
            f.write("\n")
