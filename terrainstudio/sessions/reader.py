"""``SessionReader``: open a session lazily.

Opening reads ``manifest.json`` and the small index arrays the validator checks (timestamps,
poses, keyframe / lidar / camera indices); every other array is memory-mapped on first use and
images are decoded only when asked for. Nothing in the session folder is ever written except
below ``derived/``.

Example:
    >>> s = SessionReader("sample_data/indoor_obstacles")        # doctest: +SKIP
    >>> f = s.frame(100); f.pose                                  # doctest: +SKIP
    >>> hm = s.input_heightmap(s.keyframe_for_frame(100))        # doctest: +SKIP
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import format as F
from .errors import Problem, SessionError

__all__ = ["SessionReader", "Frame", "CameraInfo"]


@dataclass(frozen=True)
class CameraInfo:
    """A pinhole camera of a session.

    Attributes:
        K: ``(3, 3)`` intrinsics in pixels for ``width x height`` images.
        T_base_camera: ``(4, 4)`` default camera(optical)-to-base_link transform.
        depth_scale: metres per unit of the 16-bit depth PNGs.
    """

    name: str
    K: np.ndarray
    width: int
    height: int
    T_base_camera: np.ndarray
    depth_scale: float = 0.001
    rgb_format: str = "png"
    has_depth: bool = False
    has_tilt: bool = False
    n_images: int = 0


@dataclass
class Frame:
    """Everything recorded at frame ``index`` (arrays are small copies; None where absent).

    ``keyframe`` is the latest keyframe at or before the frame (-1: none yet); ``lidar_scan`` the
    scan index recorded at this very frame (None: none); ``images`` maps each camera to the index
    ``m`` of its latest image at or before the frame (None: none yet).
    """

    index: int
    t_ns: int
    time_s: float
    pose: np.ndarray
    odometry: np.ndarray | None = None
    imu: np.ndarray | None = None
    joints: np.ndarray | None = None
    flipper_mode: int | None = None
    flipper_mode_name: str | None = None
    velocity: np.ndarray | None = None
    power: float | None = None
    foot_force: np.ndarray | None = None
    foot_contact: np.ndarray | None = None
    foot_positions: np.ndarray | None = None
    keyframe: int = -1
    lidar_scan: int | None = None
    images: dict[str, int | None] = field(default_factory=dict)
    truth_class: int | None = None


def _latest_at_or_before(index: np.ndarray, k: int) -> int:
    """Position of the last entry of sorted ``index`` that is <= k (-1 if none)."""
    return int(np.searchsorted(index, k, side="right")) - 1


def _frame_array(key: str, doc: str | None = None) -> property:
    """A lazy per-frame array of the session (``frames/<key>.npy``, memory-mapped) as a read-only
    property: ``(N, ...)`` indexed by frame, or None when the session does not record it."""

    def get(self) -> np.ndarray | None:
        return self._arr(F.FRAME_ARRAYS[key].path)

    spec = F.FRAME_ARRAYS[key]
    get.__doc__ = doc or f"``{tuple(spec.shape)}`` {spec.dtype}: {spec.description} (``{spec.path}``); None when not recorded."
    return property(get)


def _channel_names(key: str) -> property:
    """The manifest's ``channels.<key>`` names (empty when absent) as a property."""

    def get(self) -> list[str]:
        return list(self.manifest.get("channels", {}).get(key, []))

    get.__doc__ = f"names of ``channels.{key}`` in the manifest ([] when absent)."
    return property(get)


class SessionReader:
    """A recorded run, opened lazily.

    Args:
        path: the session folder.
        validate: ``True`` (default) runs :func:`~terrainstudio.sessions.validate.validate_session`
            on every file and field except the value scan of the big arrays (keyframe stacks,
            lidar points), which ``terrainstudio validate`` and ``SessionWriter.close`` do: it reads
            the manifest, every ``.npy`` header, the index arrays (timestamps, poses, keyframe /
            lidar / camera indices, offsets) and every image header, so opening stays under a
            second for a 20,000-frame run. ``"full"`` runs the complete check; ``False`` none.
            Raises :class:`SessionError` listing the problems on any error.
    """

    def __init__(self, path, validate: bool | str = True):
        self.path = Path(path)
        if validate not in (True, False, "full"):
            raise ValueError(f"validate: expected True, False or 'full', found {validate!r}")
        if validate:
            from .validate import validate_session

            problems = validate_session(self.path, check_contents=validate == "full")
            errors = [p for p in problems if p.severity == "error"]
            if errors:
                raise SessionError(self.path, errors)
            self.warnings = [p for p in problems if p.severity != "error"]
        else:
            self.warnings = []
        try:
            with open(self.path / F.MANIFEST) as f:
                self.manifest: dict = json.load(f)
        except (OSError, ValueError) as exc:
            from .errors import Problem

            raise SessionError(self.path, [Problem(F.MANIFEST, "file", "a readable JSON manifest", str(exc))]) from None
        self._files: dict = self.manifest.get("files", {})
        self._cache: dict[str, np.ndarray] = {}
        self._cam_frames: dict[str, np.ndarray] | None = None
        self.name: str = self.manifest.get("name", self.path.name)

    def __repr__(self) -> str:
        return f"SessionReader({str(self.path)!r}, frames={self.n_frames}, keyframes={len(self.keyframe_indices)})"

    # ------------------------------------------------------------------ arrays
    def _arr(self, rel: str) -> np.ndarray | None:
        """The array of file ``rel`` memory-mapped read-only (None when the session has none)."""
        a = self._cache.get(rel)
        if a is None:
            if rel not in self._files:
                return None
            p = self.path / rel
            shape = self._files[rel].get("shape", [1])
            if int(np.prod(shape)) == 0:
                a = np.load(p, allow_pickle=False)
            else:
                a = np.load(p, mmap_mode="r", allow_pickle=False)
            self._cache[rel] = a
        return a

    @property
    def counts(self) -> dict:
        return self.manifest.get("counts", {})

    @property
    def robot_name(self) -> str:
        return self.manifest["robot"]["name"]

    @property
    def robot_params(self) -> dict:
        return dict(self.manifest["robot"].get("params") or {})

    def robot(self):
        """The session's :class:`~terrainstudio.robots.RobotModel` (``load_robot`` with the manifest's params)."""
        from terrainstudio.robots import load_robot

        from .validate import robot_file

        p = self.robot_params
        src = robot_file(self.path, self.robot_name)  # a shipped name or a file inside the session only
        if src is None:
            raise SessionError(self.path, [Problem(F.MANIFEST, "robot.name", "a shipped robot or a .yaml file inside the session",
                                                   repr(self.robot_name)[:120], "unknown robot")])
        return load_robot(str(src), spacing=p.get("spacing"), mode=p.get("mode"))

    @property
    def n_frames(self) -> int:
        return int(self.counts["frames"])

    timestamps = _frame_array("t_ns", '``(N,)`` int64 ns.')

    @property
    def duration_s(self) -> float:
        t = self.timestamps
        return float((int(t[-1]) - int(t[0])) * 1e-9)

    poses = _frame_array("pose", '``(N, 6)`` x, y, z, roll, pitch, yaw of base_link in map.')
    odometry = _frame_array("odom")
    imu = _frame_array("imu", '``(N, 6)`` ax, ay, az [m/s^2], wx, wy, wz [rad/s] in base_link.')
    joints = _frame_array("joints")
    joint_names = _channel_names("joint_names")
    flipper_mode = _frame_array("flipper_mode")
    flipper_mode_names = _channel_names("flipper_mode_names")
    velocity = _frame_array("velocity", '``(N, 3)`` vx, vy [m/s], wz [rad/s] in base_link.')
    power = _frame_array("power")
    foot_force = _frame_array("foot_force")
    foot_contact = _frame_array("foot_contact")
    foot_positions = _frame_array("foot_positions")
    foot_names = _channel_names("foot_names")
    gps = _frame_array("gps", '``(N, 6)`` GNSS fix per frame: lat, lon [deg], alt [m], status, std_h [m], dt [s]; NaN without a fix.')

    def frame_at_time(self, t_ns: int) -> int:
        """The latest frame at or before ``t_ns`` (0 if before the first)."""
        return max(_latest_at_or_before(self.timestamps, int(t_ns)), 0)

    def frame(self, k: int) -> Frame:
        """All per-frame values of frame ``k`` (negative ``k`` counts from the end)."""
        N = self.n_frames
        if not isinstance(k, (int, np.integer)) or not -N <= k < N:
            raise IndexError(f"k: expected a frame number in [0, {N}), found {k!r}")
        k = int(k) % N
        t = self.timestamps

        def row(a):
            return None if a is None else np.array(a[k])

        fm = self.flipper_mode
        mode = None if fm is None else int(fm[k])
        names = self.flipper_mode_names
        pw = self.power
        fc = self.frame_truth_class()
        lf = self.lidar_frames
        s = int(np.searchsorted(lf, k))
        if self._cam_frames is None:
            self._cam_frames = {c: self.camera_frames(c) for c in self.cameras}
        images = {}
        for c, cf in self._cam_frames.items():
            m = _latest_at_or_before(cf, k)
            images[c] = None if m < 0 else m
        return Frame(
            index=k,
            t_ns=int(t[k]),
            time_s=float((int(t[k]) - int(t[0])) * 1e-9),
            pose=np.array(self.poses[k]),
            odometry=row(self.odometry),
            imu=row(self.imu),
            joints=row(self.joints),
            flipper_mode=mode,
            flipper_mode_name=None if mode is None or mode >= len(names) else names[mode],
            velocity=row(self.velocity),
            power=None if pw is None else float(pw[k]),
            foot_force=row(self.foot_force),
            foot_contact=row(self.foot_contact),
            foot_positions=row(self.foot_positions),
            keyframe=self.keyframe_for_frame(k),
            lidar_scan=s if s < len(lf) and int(lf[s]) == k else None,
            images=images,
            truth_class=None if fc is None else int(fc[k]),
        )

    # ------------------------------------------------------------------ keyframes
    @property
    def keyframe_indices(self) -> np.ndarray:
        """``(K,)`` int64 frame numbers of the keyframes (empty when none)."""
        a = self._arr(F.KEYFRAME_ARRAYS["frame_index"].path)
        return np.zeros(0, np.int64) if a is None else a

    @property
    def keyframe_grid(self) -> dict | None:
        """``{"shape": [H, W], "resolution", "center", "frame", "feature_names"}`` of the keyframe maps."""
        return self.manifest.get("keyframes")

    @property
    def feature_names(self) -> list[str]:
        g = self.keyframe_grid or {}
        return list(g.get("feature_names", []))

    def keyframe_for_frame(self, k: int) -> int:
        """Position ``kf`` of the latest keyframe at or before frame ``k`` (-1 when none)."""
        return _latest_at_or_before(self.keyframe_indices, int(k))

    def _kf_check(self, kf: int) -> int:
        K = len(self.keyframe_indices)
        if not isinstance(kf, (int, np.integer)) or not 0 <= kf < K:
            raise IndexError(f"kf: expected a keyframe position in [0, {K}), found {kf!r}")
        return int(kf)

    def _kf_heightmap(self, kf: int, layers: dict, what: str):
        from terrainstudio.core.heightmap import Heightmap

        g = self.keyframe_grid
        k = int(self.keyframe_indices[kf])
        pose = np.array(self.poses[k])
        meta = {
            "keyframe": kf,
            "frame_index": k,
            "t_ns": int(self.timestamps[k]),
            "pose": pose.tolist(),
            "pose_xyz_yaw": [float(pose[0]), float(pose[1]), float(pose[2]), float(pose[5])],
            "layer": what,
            "session": self.name,
        }
        return Heightmap(layers, g["resolution"], tuple(g["center"]), g["frame"], meta)

    def input_heightmap(self, kf: int):
        """Robot-centric sparse input of keyframe ``kf``: layers ``elevation`` (NaN unknown) + feature channels."""
        kf = self._kf_check(kf)
        layers = {"elevation": np.array(self._arr(F.KEYFRAME_ARRAYS["sparse"].path)[kf])}
        feats = self._arr(F.KEYFRAME_ARRAYS["features"].path)
        if feats is not None:
            for c, n in enumerate(self.feature_names):
                layers[n] = np.array(feats[kf, c])
        return self._kf_heightmap(kf, layers, "sparse")

    def input_features(self, kf: int) -> np.ndarray | None:
        """``(C, H, W)`` float32 feature channels of keyframe ``kf`` (None when the session has none)."""
        kf = self._kf_check(kf)
        feats = self._arr(F.KEYFRAME_ARRAYS["features"].path)
        return None if feats is None else np.array(feats[kf])

    def ground_truth_heightmap(self, kf: int):
        """Robot-centric dense ground truth (from all measurements of the run) of keyframe ``kf``."""
        kf = self._kf_check(kf)
        return self._kf_heightmap(kf, {"elevation": np.array(self._arr(F.KEYFRAME_ARRAYS["ground_truth"].path)[kf])}, "ground_truth")

    def truth_support_heightmap(self, kf: int):
        """Robot-centric true rigid support of keyframe ``kf`` (truth; None when not recorded)."""
        kf = self._kf_check(kf)
        a = self._arr(F.TRUTH_ARRAYS["keyframes_support"].path)
        if a is None:
            return None
        return self._kf_heightmap(kf, {"elevation": np.array(a[kf])}, "truth_support")

    def keyframe_truth_class(self, kf: int) -> np.ndarray | None:
        """``(H, W)`` int16 terrain class per cell of keyframe ``kf`` (truth; None when not recorded)."""
        kf = self._kf_check(kf)
        a = self._arr(F.TRUTH_ARRAYS["keyframes_class"].path)
        return None if a is None else np.array(a[kf])

    # ------------------------------------------------------------------ truth
    @property
    def truth_class_names(self) -> list[str]:
        return list((self.manifest.get("truth") or {}).get("class_names", []))

    @property
    def has_truth(self) -> bool:
        return bool((self.manifest.get("truth") or {}).get("present", False))

    def frame_truth_class(self) -> np.ndarray | None:
        """``(N,)`` int16 terrain class under the robot per frame (truth)."""
        return self._arr(F.TRUTH_ARRAYS["frame_class"].path)

    @property
    def truth_poses(self) -> np.ndarray | None:
        """``(N, 6)`` float64 true (noise-free) x, y, z, roll, pitch, yaw of base_link in map
        (truth, simulator only; :attr:`poses` is the recorded estimate). None when absent."""
        return self._arr(F.TRUTH_ARRAYS["frame_pose"].path)

    def world_truth(self) -> dict | None:
        """World truth: ``{"support": Heightmap|None, "class_map": (H, W) int16|None, "class_names", "grid"}``.

        The support Heightmap carries the class map as its ``label`` layer too. None when absent.
        """
        t = self.manifest.get("truth") or {}
        grid = t.get("world")
        if not grid:
            return None
        from terrainstudio.core.heightmap import Heightmap

        sup = self._arr(F.TRUTH_ARRAYS["world_support"].path)
        cls = self._arr(F.TRUTH_ARRAYS["world_class"].path)
        cls = None if cls is None else np.array(cls)
        support = None
        if sup is not None:
            layers = {"elevation": np.array(sup)}
            if cls is not None:
                layers["label"] = cls
            support = Heightmap(layers, grid["resolution"], tuple(grid["center"]), grid["frame"], {"layer": "truth_support"})
        return {"support": support, "class_map": cls, "class_names": self.truth_class_names, "grid": grid}

    # ------------------------------------------------------------------ lidar
    @property
    def lidar_frames(self) -> np.ndarray:
        """``(S,)`` int64 frame numbers of the lidar scans (empty when none)."""
        a = self._arr(F.LIDAR_ARRAYS["frame_index"].path)
        return np.zeros(0, np.int64) if a is None else a

    def lidar_scan_at(self, s: int) -> np.ndarray:
        """Scan ``s``: ``(P, 4)`` float32 x, y, z [m] in base_link at its frame, intensity."""
        S = len(self.lidar_frames)
        if not 0 <= s < S:
            raise IndexError(f"s: expected a scan index in [0, {S}), found {s}")
        off = self._arr(F.LIDAR_ARRAYS["offsets"].path)
        return np.array(self._arr(F.LIDAR_ARRAYS["points"].path)[int(off[s]) : int(off[s + 1])])

    def lidar_scan(self, frame_index: int) -> np.ndarray | None:
        """The scan recorded at frame ``frame_index`` as ``(P, 4)``, or None if none was."""
        lf = self.lidar_frames
        s = int(np.searchsorted(lf, frame_index))
        if s >= len(lf) or int(lf[s]) != frame_index:
            return None
        return self.lidar_scan_at(s)

    # ------------------------------------------------------------------ cameras
    @property
    def cameras(self) -> list[str]:
        return list((self.manifest.get("sensors") or {}).get("cameras", {}))

    def _cam(self, name: str) -> dict:
        cams = (self.manifest.get("sensors") or {}).get("cameras", {})
        if name not in cams:
            raise KeyError(f"camera: expected one of {sorted(cams)}, found {name!r}")
        return cams[name]

    def camera(self, name: str) -> CameraInfo:
        c = self._cam(name)
        return CameraInfo(
            name=name,
            K=np.asarray(c["K"], np.float64),
            width=int(c["width"]),
            height=int(c["height"]),
            T_base_camera=np.asarray(c["T_base_camera"], np.float64),
            depth_scale=float(c.get("depth_scale", 0.001)),
            rgb_format=c.get("rgb_format", "png"),
            has_depth=bool(c.get("depth", False)),
            has_tilt=bool(c.get("tilt", False)),
            n_images=int(c.get("n_images", 0)),
        )

    def camera_frames(self, name: str) -> np.ndarray:
        """``(M,)`` int64 frame number of each image of camera ``name``."""
        self._cam(name)
        a = self._arr(F.camera_array_specs(name)["frame_index"].path)
        return np.zeros(0, np.int64) if a is None else a

    def _m(self, name: str, m: int) -> int:
        M = int(self._cam(name).get("n_images", 0))
        if not isinstance(m, (int, np.integer)) or not 0 <= m < M:
            raise IndexError(f"m: expected an image index of camera {name!r} in [0, {M}), found {m!r}")
        return int(m)

    def image(self, name: str, m: int) -> np.ndarray:
        """Image ``m`` of camera ``name``: ``(h, w, 3)`` uint8 RGB, decoded now."""
        import cv2

        m = self._m(name, m)
        p = self.path / F.image_path(name, m, self._cam(name).get("rgb_format", "png"))
        bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SessionError(self.path, [_problem_unreadable(p, self.path)])
        return np.ascontiguousarray(bgr[..., ::-1])

    def depth(self, name: str, m: int) -> np.ndarray | None:
        """Depth of image ``m``: ``(h, w)`` float32 metres along the optical axis, NaN unknown (None: no depth)."""
        import cv2

        m = self._m(name, m)
        c = self._cam(name)
        if not c.get("depth", False):
            return None
        p = self.path / F.depth_path(name, m)
        raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise SessionError(self.path, [_problem_unreadable(p, self.path)])
        d = raw.astype(np.float32) * np.float32(c.get("depth_scale", 0.001))
        d[raw == 0] = np.nan
        return d

    def camera_tilt(self, name: str) -> np.ndarray | None:
        """``(M,)`` float64 tilt [rad] (elevation of the optical axis above the horizontal) per image."""
        self._cam(name)
        return self._arr(F.camera_array_specs(name)["tilt"].path)

    def camera_pose(self, name: str, m: int) -> np.ndarray:
        """``(4, 4)`` camera-to-base_link transform of image ``m`` (per-image when recorded)."""
        m = self._m(name, m)
        a = self._arr(F.camera_array_specs(name)["T_base_camera"].path)
        return np.array(a[m]) if a is not None else np.asarray(self._cam(name)["T_base_camera"], np.float64)

    def _truth_png(self, rel: str) -> np.ndarray:
        import cv2

        p = self.path / rel
        a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if a is None:
            raise SessionError(self.path, [_problem_unreadable(p, self.path)])
        return a

    def truth_holds(self, name: str, m: int) -> np.ndarray | None:
        """``(h, w)`` uint8 true hold class map of image ``m`` (0 none, 1 foot, 2 hand, 3 both) or None."""
        m = self._m(name, m)
        tc = ((self.manifest.get("truth") or {}).get("cameras") or {}).get(name, {})
        return self._truth_png(F.truth_holds_path(name, m)) if tc.get("holds") else None

    def truth_image_class(self, name: str, m: int) -> np.ndarray | None:
        """``(h, w)`` uint8 true terrain class per pixel of image ``m``, or None."""
        m = self._m(name, m)
        tc = ((self.manifest.get("truth") or {}).get("cameras") or {}).get(name, {})
        return self._truth_png(F.truth_class_path(name, m)) if tc.get("class") else None

    # ------------------------------------------------------------------ derived / summary
    @property
    def derived_dir(self) -> Path:
        """``<session>/derived`` (created on demand): computed results, never part of the recording."""
        d = self.path / F.DERIVED_DIR
        d.mkdir(exist_ok=True)
        return d

    def summary(self) -> dict:
        """A small JSON-able description (for ``terrainstudio info`` and the web app's session list)."""
        m = self.manifest
        p = self.poses
        xy = np.asarray(p[:, :2])
        dist = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()) if len(xy) > 1 else 0.0
        present = [n for n, s in F.FRAME_ARRAYS.items() if s.path in self._files]
        return {
            "name": self.name,
            "path": str(self.path),
            "description": m.get("description", ""),
            "schema_version": m.get("schema_version"),
            "robot": m.get("robot"),
            "n_frames": self.n_frames,
            "duration_s": round(self.duration_s, 3),
            "rate_hz": round((self.n_frames - 1) / self.duration_s, 3) if self.duration_s > 0 else None,
            "distance_m": round(dist, 3),
            "frame_arrays": present,
            "keyframes": len(self.keyframe_indices),
            "keyframe_grid": {k: v for k, v in (self.keyframe_grid or {}).items() if k != "layers"} or None,
            "lidar_scans": len(self.lidar_frames),
            "lidar_points": int(self.counts.get("lidar_points", 0)),
            "cameras": {c: {"images": int(self._cam(c).get("n_images", 0)), "size": [self._cam(c)["width"], self._cam(c)["height"]], "depth": bool(self._cam(c).get("depth"))} for c in self.cameras},
            "truth": {
                "present": self.has_truth,
                "class_names": self.truth_class_names,
                "files": (m.get("truth") or {}).get("files", []),
            },
            "warnings": [str(w) for w in self.warnings],
        }


def _problem_unreadable(p: Path, root: Path):
    from .errors import Problem

    rel = str(p.relative_to(root)) if p.is_relative_to(root) else str(p)
    return Problem(rel, "file", "a decodable image", "a missing or undecodable file")
