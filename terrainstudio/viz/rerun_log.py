"""Log a recorded run (a session) to a rerun recording (``.rrd``) that opens ready to read.

What goes where (entity paths; all documented in docs/RERUN.md):

* timelines ``frame`` (sequence = frame index) and ``time`` (timestamp = the frame's ``t_ns``);
* ``world`` — z-up (ROS REP 103); ``world/trajectory/{ground_truth,odometry,predicted}`` line
  strips (static); ``world/robot`` the robot's ``Transform3D`` per frame (translation = pose x, y,
  z; quaternion xyzw of ``Rz(yaw) Ry(pitch) Rx(roll)``); ``world/robot/mass_points`` the robot's
  mass points in its own frame (radius ~ mass^(1/3)), re-logged where the joint angles change;
* ``world/robot/<camera>`` static extrinsics (``T_base_camera``) + ``Pinhole``; below it ``rgb``
  (``EncodedImage``, JPEG), ``depth`` (``EncodedDepthImage`` 16-bit PNG, or ``DepthImage`` with
  ``depth="raw"``), ``labels`` (``SegmentationImage`` of label masks), ``truth_class`` and
  ``truth_holds`` (simulator truth);
* ``world/terrain`` the keyframe pose (yaw-aligned, gravity-aligned) and below it
  ``ground_truth`` / ``predicted/<map method>`` as ``Mesh3D`` for an evenly spaced subset of
  keyframes (``max_meshes``, decimated by ``mesh_stride``); ``world/truth_terrain`` the simulator's
  world support map as one static mesh;
* ``maps/<layer>`` every keyframe's robot-centric maps as colormapped JPEG images (sparse input,
  ground truth, truth support, ``predicted/<map method>`` and ``error/<map method>`` for every
  cached map method), seen from above with +x up; ``maps/truth_class`` / ``maps/labels`` as
  ``SegmentationImage``;
* ``world/labels/footholds`` the labelled footholds / track contacts (``Points3D`` with class ids);
* ``log/transitions`` terrain transitions (``TextLog``); ``log/truth_transitions`` the
  simulator's class changes;
* ``plots/...`` ``Scalars`` time series: roll, pitch (degrees) and z ground truth vs the
  prediction of every cached pose source (``.../predicted/<source>``), their errors
  ``plots/error/<source>/{roll,pitch,z,magnitude}``, speed, power, cost of transport
  ``CoT = P / (m g v)`` (doc 003 eq. 1).

Per-frame series go through ``send_columns`` in one call per entity; keyframe maps and images
go in batches.

Example:
    >>> from terrainstudio.viz.rerun_log import log_session, RerunLogConfig   # doctest: +SKIP
    >>> summary = log_session("data/run1", "run1.rrd", RerunLogConfig(frames=(0, 500)))  # doctest: +SKIP
"""

from __future__ import annotations

import os
import time as _time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from terrainstudio.core.grid import axis_centers
from terrainstudio.core.rotations import rpy_to_quat_xyzw, wrap_angle

from .rerun_colormap import colorize, colormap_lut, encode_jpeg, encode_png, map_picture_view, robust_range
from .rerun_sources import LabelData, Predictions, TerrainClass, load_predictions, name_list, truth_classes

__all__ = [
    "RerunLogConfig",
    "RerunLogSummary",
    "log_session",
    "parse_frames",
    "build_blueprint",
    "heightmap_mesh",
    "cost_of_transport",
    "tilt_error",
    "HOLD_CLASSES",
    "G",
]

G = 9.81  # m s^-2, doc 003 eq. 1
ProgressFn = Callable[[str, int, int], None]

#: Hold classes of doc 004 painting (foot = blue, hand = green, both = red).
HOLD_CLASSES = [TerrainClass(1, "foothold", (0, 0, 255)), TerrainClass(2, "handhold", (0, 255, 0)), TerrainClass(3, "both", (255, 0, 0))]

#: Map picture layers; ``predicted_support`` stands for ``maps/predicted/<method>`` of every cached
#: map method and ``support_error`` for their errors ``maps/error/<method>``.
MAP_LAYERS = ("sparse", "ground_truth", "truth_support", "predicted_support", "support_error")


@dataclass
class RerunLogConfig:
    """What to put in a recording.

    Attributes:
        frames: half-open frame range ``(a, b)``; None = the whole run.
        with_derived: include cached predictions from ``<session>/derived``.
        cameras: camera names to log (None = all).
        image_every: log every n-th camera frame (1 = all).
        depth: ``"encoded"`` (16-bit PNG, small), ``"raw"`` (uncompressed ``DepthImage``) or ``"none"``.
        jpeg_quality: JPEG quality of RGB images and map pictures.
        map_layers: which keyframe map pictures to log (subset of ``MAP_LAYERS``).
        mesh_stride: decimation of the keyframe meshes (4: 256x256 -> 64x64 vertices).
        max_meshes: at most this many keyframes get 3-D meshes (evenly spaced); 0 = none.
        segmentation_stride: decimation of the map class masks.
        lidar_every: log every n-th lidar scan as points (0 = none).
        pose_method, map_method: which cached results to log with ``with_derived``: None = all
            (the newest result of every pose source / map method), else names (a list or a
            comma-separated string): pose methods or pose sources (the ``map`` the pose was
            solved on: ``li``, a model name, ...), map methods.
        application_id, recording_id: rerun store identity (recording_id defaults to the session name).
        batch: images / maps per ``send_columns`` call.
        workers: threads that colour-map and encode keyframe maps (OpenCV releases the GIL).
    """

    frames: tuple[int, int] | None = None
    with_derived: bool = False
    cameras: list[str] | None = None
    image_every: int = 1
    depth: str = "encoded"
    jpeg_quality: int = 85
    map_layers: tuple[str, ...] = MAP_LAYERS
    mesh_stride: int = 4
    max_meshes: int = 200
    segmentation_stride: int = 2
    lidar_every: int = 0
    pose_method: tuple[str, ...] | str | None = None
    map_method: tuple[str, ...] | str | None = None
    application_id: str = "terrainstudio"
    recording_id: str | None = None
    batch: int = 64
    workers: int = field(default_factory=lambda: max(1, min(4, os.cpu_count() or 1)))

    def __post_init__(self) -> None:
        if self.depth not in ("encoded", "raw", "none"):
            raise ValueError(f"depth: expected 'encoded', 'raw' or 'none', found {self.depth!r}")
        for name in ("image_every", "mesh_stride", "segmentation_stride", "batch", "workers"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: expected an integer >= 1, found {getattr(self, name)!r}")
        if self.max_meshes < 0 or self.lidar_every < 0:
            raise ValueError(f"max_meshes, lidar_every: expected >= 0, found {self.max_meshes}, {self.lidar_every}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality: expected 1..100, found {self.jpeg_quality}")
        self.pose_method, self.map_method = name_list(self.pose_method), name_list(self.map_method)
        bad = [m for m in self.map_layers if m not in MAP_LAYERS]
        if bad:
            raise ValueError(f"map_layers: expected names from {MAP_LAYERS}, found {bad}")


@dataclass
class RerunLogSummary:
    """What was written."""

    path: Path
    frame_range: tuple[int, int]
    n_frames: int
    n_keyframes: int
    n_map_images: int
    n_meshes: int
    images: dict[str, int] = field(default_factory=dict)
    depth_images: dict[str, int] = field(default_factory=dict)
    n_transitions: int = 0
    n_label_classes: int = 0
    with_predictions: bool = False
    map_methods: list[str] = field(default_factory=list)
    pose_sources: list[str] = field(default_factory=list)
    bytes: int = 0
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    stage_seconds: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["path"] = str(self.path)
        d["frame_range"] = list(self.frame_range)
        return d


def parse_frames(spec: str | None, n_frames: int) -> tuple[int, int]:
    """``"A:B"`` (half-open, like a Python slice; either end may be omitted, negatives count from
    the end) -> ``(a, b)`` with ``0 <= a < b <= n_frames``."""
    if spec is None or str(spec).strip() in ("", ":"):
        return 0, n_frames
    s = str(spec).strip()
    if ":" not in s:
        raise ValueError(f"frames: expected 'A:B' (half-open frame range), found {spec!r}")
    lo, hi = s.split(":", 1)
    try:
        a = int(lo) if lo.strip() else 0
        b = int(hi) if hi.strip() else n_frames
    except ValueError as exc:
        raise ValueError(f"frames: expected integers in 'A:B', found {spec!r}") from exc
    return _check_range((a, b), n_frames, spec)


def _check_range(rng: tuple[int, int], n_frames: int, spec=None) -> tuple[int, int]:
    a, b = int(rng[0]), int(rng[1])
    a = a + n_frames if a < 0 else a
    b = b + n_frames if b < 0 else b
    b = min(b, n_frames)
    if not 0 <= a < b:
        raise ValueError(f"frames: expected a non-empty range inside 0:{n_frames}, found {spec if spec is not None else rng!r}")
    return a, b


def cost_of_transport(power: np.ndarray, mass: float, speed: np.ndarray, min_speed: float = 0.05) -> np.ndarray:
    """Cost of transport ``CoT = P / (m g v)`` (doc 003 eq. 1), NaN where ``v < min_speed``.

    Args:
        power: ``(N,)`` W; mass: kg; speed: ``(N,)`` m/s.
    """
    if not mass > 0:
        raise ValueError(f"mass: expected a positive mass in kg, found {mass}")
    p = np.asarray(power, float)
    v = np.asarray(speed, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        cot = p / (mass * G * v)
    return np.where(v >= min_speed, cot, np.nan)


def heightmap_mesh(heights: np.ndarray, resolution: float, center=(0.0, 0.0), stride: int = 4):
    """A triangle mesh of a heightmap layer, decimated by ``stride``.

    Args:
        heights: ``(H, W)`` float, NaN = unknown (axis 0 = x, axis 1 = y).
        resolution: cell size (m); center: ``(cx, cy)`` of the map.
        stride: take every ``stride``-th cell on both axes.

    Returns:
        ``(vertices (V, 3) float32, triangles (T, 3) uint32, known (V,) bool)`` with
        ``V = ceil(H/stride) * ceil(W/stride)``; unknown heights are set to the lowest known
        height (``known`` marks them) so the triangle list is the same for every map of a shape.
    """
    h = np.asarray(heights, np.float32)[::stride, ::stride]
    Hs, Ws = h.shape
    H, W = np.asarray(heights).shape
    X, Y = np.meshgrid(axis_centers(H, resolution, center[0])[::stride], axis_centers(W, resolution, center[1])[::stride], indexing="ij")
    known = np.isfinite(h)
    fill = np.nanmin(h) if known.any() else 0.0
    Z = np.where(known, h, fill)
    verts = np.stack([X, Y, Z], -1).reshape(-1, 3).astype(np.float32)
    return verts, grid_triangles(Hs, Ws), known.reshape(-1)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unit vertex normals ``(V, 3)`` float32 of a triangle mesh: the area-weighted sum of the normals
    of the faces around each vertex, turned to point up (+z) for a terrain (rerun lights a mesh
    with normals; without them it is drawn unlit). A vertex of no face gets (0, 0, 1)."""
    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64)
    n = np.zeros_like(v)
    if len(t):
        fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])  # |fn| = 2 * area
        for k in range(3):
            np.add.at(n, t[:, k], fn)
    n[n[:, 2] < 0] *= -1.0
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(ln > 1e-12, n / np.maximum(ln, 1e-12), np.array([0.0, 0.0, 1.0]))
    return n.astype(np.float32)


def grid_triangles(Hs: int, Ws: int) -> np.ndarray:
    """Two triangles per grid quad of an ``(Hs, Ws)`` vertex grid (row-major vertex ids): ``(T, 3)`` uint32."""
    v = np.arange(Hs * Ws, dtype=np.uint32).reshape(Hs, Ws)
    a, b, c, d = v[:-1, :-1], v[1:, :-1], v[:-1, 1:], v[1:, 1:]
    t1 = np.stack([a, b, d], -1).reshape(-1, 3)
    t2 = np.stack([a, d, c], -1).reshape(-1, 3)
    return np.concatenate([t1, t2], 0)


def _slug(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "_-" else "_" for ch in str(name)) or "_"


def build_blueprint(cameras: list[str], map_layers: list[str], has_predictions: bool = False, pose_sources: list[str] = (),
                    class_maps: list[str] = ()):
    """The default layout: 3-D view and terrain transitions on the left; camera images and map
    pictures (tabs) and time series (tabs) on the right; the time panel on the ``frame`` timeline.

    Args:
        cameras: camera names; map_layers: entity names under ``maps/`` (``predicted/<m>`` and
            ``error/<m>`` included: the errors get a grid of their own).
        has_predictions: kept for the callers; without ``pose_sources`` there is no errors plot (it
            would be empty: the map errors are pictures).
        pose_sources: the pose sources of ``plots/error/<source>``: one error view per quantity
            (roll, pitch, z, magnitude) comparing the sources.
        class_maps: the class maps logged under ``maps/`` (``truth_class``, ``labels``): views in the
            keyframe maps grid (the map legend has a view of its own there).
    """
    import rerun.blueprint as rrb

    left = rrb.Vertical(
        rrb.Spatial3DView(origin="world", name="3D"),
        rrb.TextLogView(origin="log", name="Terrain transitions"),
        row_shares=[4, 1],
    )
    image_views = [rrb.Spatial2DView(origin=f"world/robot/{_slug(c)}", name=c) for c in cameras]
    errors = [m for m in map_layers if m.startswith("error/")]
    heights = [m for m in map_layers if m not in errors] + [m for m in class_maps if m not in map_layers]
    for name, group in (("keyframe maps", heights), ("map errors (pred - truth)", errors)):
        if group:
            image_views.append(rrb.Grid(*[rrb.Spatial2DView(origin=f"maps/{m}", name=m) for m in group], name=name))
    if map_layers:
        image_views.append(rrb.TextDocumentView(origin="maps/legend", name="map legend"))
    plots = [
        rrb.TimeSeriesView(origin="plots/attitude", name="roll, pitch [deg]"),
        rrb.TimeSeriesView(origin="plots/z", name="z [m]"),
    ]
    if pose_sources:
        for q, title in (("magnitude", "error magnitude [deg]"), ("roll", "roll error [deg]"), ("pitch", "pitch error [deg]"), ("z", "z error [m]")):
            contents = [f"+ /plots/error/{_slug(src)}/{q}" for src in pose_sources]
            plots.append(rrb.TimeSeriesView(origin="plots/error", contents=contents, name=title))
    # no pose predictions: no (empty) errors view; map errors are pictures of the maps grid
    # speed, power and CoT apart: three units, three plots; the recorded sensors
    plots += [rrb.TimeSeriesView(origin="plots/imu", name="IMU"), rrb.TimeSeriesView(origin="plots/joints", name="joints [deg]"),
              rrb.TimeSeriesView(origin="plots/foot_force", name="foot forces [N]"),
              rrb.TimeSeriesView(origin="plots/foot_contact", name="foot contacts [1 stance]")]
    plots += [rrb.TimeSeriesView(origin="plots/energy/speed", name="speed [m/s]"),
              rrb.TimeSeriesView(origin="plots/energy/power", name="power [W]"),
              rrb.TimeSeriesView(origin="plots/energy/cot", name="cost of transport [-]")]
    right_parts = []
    if image_views:
        right_parts.append(rrb.Tabs(*image_views, name="images"))
    right_parts.append(rrb.Tabs(*plots, name="time series"))
    right = rrb.Vertical(*right_parts)
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[3, 2]),
        rrb.TimePanel(timeline="frame"),
    )


class _Progress:
    def __init__(self, fn: ProgressFn | None, total: int) -> None:
        self.fn, self.total, self.done = fn, max(int(total), 1), 0

    def step(self, stage: str, n: int = 1) -> None:
        self.done = min(self.done + n, self.total)
        if self.fn is not None:
            self.fn(stage, self.done, self.total)


def _open_reader(session):
    if isinstance(session, (str, Path)):
        from terrainstudio.sessions.reader import SessionReader

        return SessionReader(Path(session))
    return session


def log_session(
    session,
    out: str | Path,
    config: RerunLogConfig | None = None,
    labels: LabelData | None = None,
    predictions: Predictions | None = None,
    progress: ProgressFn | None = None,
) -> RerunLogSummary:
    """Write a rerun recording of a session.

    Args:
        session: a ``SessionReader`` or a session folder.
        out: the ``.rrd`` to write (written to a temporary sibling, then renamed).
        config: what to log (defaults: everything, whole run).
        labels: terrain labels (``rerun_sources.load_labels``) or None.
        predictions: cached predictions; with ``config.with_derived`` and None they are loaded
            from ``<session>/derived``.
        progress: ``progress(stage, done, total)`` called as work completes.

    Returns:
        a :class:`RerunLogSummary`.
    """
    import rerun as rr

    cfg = config or RerunLogConfig()
    reader = _open_reader(session)
    out = Path(out)
    if out.suffix != ".rrd":
        raise ValueError(f"out: expected a path ending in .rrd, found {str(out)!r}")
    out.parent.mkdir(parents=True, exist_ok=True)
    t_start, c_start = _time.perf_counter(), _time.process_time()

    n = int(reader.n_frames)
    a, b = _check_range(cfg.frames, n) if cfg.frames is not None else (0, n)
    if cfg.with_derived and predictions is None:
        predictions = load_predictions(reader, cfg.pose_method, cfg.map_method)
    if not cfg.with_derived:
        predictions = None
    pose_preds = predictions.poses if predictions is not None else []

    frames = np.arange(a, b, dtype=np.int64)
    t_ns = np.asarray(reader.timestamps, np.int64)
    kf_frames_all = np.asarray(reader.keyframe_indices, np.int64) if reader.keyframe_indices is not None else np.zeros(0, np.int64)
    kf_sel = np.nonzero((kf_frames_all >= a) & (kf_frames_all < b))[0]
    cameras = [c for c in (cfg.cameras if cfg.cameras is not None else list(reader.cameras or []))]
    unknown = [c for c in cameras if c not in (reader.cameras or [])]
    if unknown:
        raise ValueError(f"cameras: expected names from {list(reader.cameras or [])}, found {unknown}")
    cam_sel: dict[str, np.ndarray] = {}
    for c in cameras:
        cf = np.asarray(reader.camera_frames(c), np.int64)
        m = np.nonzero((cf >= a) & (cf < b))[0][:: cfg.image_every]
        cam_sel[c] = m
    total_units = 2 + len(kf_sel) + sum(len(m) for m in cam_sel.values())
    prog = _Progress(progress, total_units)

    summary = RerunLogSummary(out, (a, b), b - a, len(kf_sel), 0, 0)
    if cfg.with_derived and predictions is None:
        summary.notes.append("with_derived: no cached predictions in <session>/derived/infer")
    if predictions is not None:
        summary.map_methods = [mp.method for mp in predictions.maps]
    present_layers = _present_map_layers(reader, kf_sel, cfg, predictions)
    class_maps = []
    if len(kf_sel) and hasattr(reader, "keyframe_truth_class") and truth_classes(reader):
        class_maps.append("truth_class")
    if len(kf_sel) and labels is not None and labels.map_mask is not None:
        class_maps.append("labels")
    blueprint = build_blueprint([c for c in cameras], present_layers, bool(pose_preds), [p.source for p in pose_preds], class_maps)

    tmp = out.with_name(out.name + ".partial")
    # a recording id of its own per recording (two recordings of one session do not merge in the viewer)
    rec = rr.RecordingStream(cfg.application_id, recording_id=cfg.recording_id or f"{reader.name}-{uuid.uuid4().hex[:12]}")
    rec.save(str(tmp), default_blueprint=blueprint)
    pool = ThreadPoolExecutor(max_workers=cfg.workers) if cfg.workers > 1 else None
    try:
        def idx(fr: np.ndarray):
            fr = np.asarray(fr, np.int64)
            # "time": a duration since the session's first frame (a run that starts at t = 0 showed 1970 dates)
            return [rr.TimeColumn("frame", sequence=fr), rr.TimeColumn("time", duration=(t_ns[fr] - t_ns[0]).astype("timedelta64[ns]"))]

        clock = _StageClock(summary)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        _log_robot_and_series(rec, rr, reader, frames, idx, predictions, summary)
        clock.lap("series")
        prog.step("trajectory and time series")
        _log_labels(rec, rr, reader, labels, a, b, idx, summary)
        _log_truth_world(rec, rr, reader, cfg)
        clock.lap("labels_world")
        prog.step("labels")
        _log_keyframes(rec, rr, reader, kf_frames_all, kf_sel, idx, cfg, predictions, labels, present_layers, summary, prog, pool)
        clock.lap("keyframes")
        for c in cameras:
            _log_camera(rec, rr, reader, c, cam_sel[c], idx, cfg, labels, summary, prog, pool)
        clock.lap("cameras")
        if cfg.lidar_every:
            _log_lidar(rec, rr, reader, a, b, idx, cfg)
            clock.lap("lidar")
        rec.flush()
        clock.lap("flush")
        ok = True
    except BaseException:
        ok = False
        raise
    finally:
        if pool is not None:
            pool.shutdown(wait=True)
        rec.disconnect()
        if not ok:  # no half-written recording is left behind
            tmp.unlink(missing_ok=True)
    os.replace(tmp, out)
    summary.bytes = out.stat().st_size
    summary.seconds = _time.perf_counter() - t_start
    summary.cpu_seconds = _time.process_time() - c_start
    return summary


class _StageClock:
    """Wall seconds per stage into ``summary.stage_seconds``."""

    def __init__(self, summary: RerunLogSummary) -> None:
        self.summary, self.t = summary, _time.perf_counter()

    def lap(self, name: str) -> None:
        now = _time.perf_counter()
        self.summary.stage_seconds[name] = round(now - self.t, 4)
        self.t = now


# ---------------------------------------------------------------------------------------------
# parts


def _robot(reader, summary):
    try:
        return reader.robot()
    except Exception as exc:  # robot model missing from this installation: the rest still logs
        summary.notes.append(f"robot model unavailable ({type(exc).__name__}: {exc}); no mass points / CoT")
        return None


def _log_robot_and_series(rec, rr, reader, frames, idx, predictions: Predictions | None, summary) -> None:
    poses = np.asarray(reader.poses, np.float64)[frames]
    x, y, z, roll, pitch, yaw = poses.T
    quat = rpy_to_quat_xyzw(roll, pitch, yaw)
    rec.send_columns("world/robot", indexes=idx(frames), columns=rr.Transform3D.columns(translation=poses[:, :3], quaternion=quat))
    rec.log("world/trajectory/ground_truth", rr.LineStrips3D([poses[:, :3]], colors=[[40, 200, 40]], radii=[0.02], labels=["ground truth"]), static=True)
    odom = getattr(reader, "odometry", None)
    if odom is not None:
        op = np.asarray(odom, np.float64)[frames]
        rec.log("world/trajectory/odometry", rr.LineStrips3D([op[:, :3]], colors=[[230, 160, 30]], radii=[0.015], labels=["odometry"]), static=True)

    robot = _robot(reader, summary)
    if robot is not None:
        pts = np.asarray(robot.points, np.float32)
        masses = np.asarray(robot.masses, np.float64)
        radii = (0.04 * np.cbrt(masses / max(masses.mean(), 1e-9))).astype(np.float32)
        joints = getattr(reader, "joints", None)
        keep = None
        if joints is not None and len(getattr(robot, "joint_names", []) or []) > 0:
            J = np.asarray(joints, np.float64)[frames]
            dif = np.abs(np.diff(J, axis=0)).max(axis=1) if len(J) > 1 else np.zeros(0)
            if dif.size and dif.max() > 1e-3:
                # re-log only where the joint angles moved (> 1 mrad) since the last logged frame
                keep, last = [0], J[0]
                for k in np.nonzero(dif > 1e-3)[0] + 1:  # loop over change points only
                    if np.abs(J[k] - last).max() > 1e-3:
                        keep.append(int(k))
                        last = J[k]
                keep = np.asarray(keep)
        if keep is None:
            rec.log("world/robot/mass_points", rr.Points3D(pts, radii=radii, colors=[[220, 60, 60]]), static=True)
        else:
            # static data shadows temporal data of the same component in rerun: only the parts that
            # never change are static, the positions are temporal
            rec.log("world/robot/mass_points", rr.Points3D.from_fields(radii=radii, colors=[[220, 60, 60]]), static=True)
            P = np.asarray(robot.points_at(_joints_for_robot(J[keep], reader, robot)), np.float32)  # (B, N, 3)
            rec.send_columns(
                "world/robot/mass_points",
                indexes=idx(frames[keep]),
                columns=rr.Points3D.columns(positions=P.reshape(-1, 3)).partition([P.shape[1]] * P.shape[0]),
            )

    # time series
    deg = 180.0 / np.pi
    rec.log("plots/attitude/roll/ground_truth", rr.SeriesLines(colors=[[31, 119, 180]], names=["roll GT [deg]"]), static=True)
    rec.log("plots/attitude/pitch/ground_truth", rr.SeriesLines(colors=[[255, 127, 14]], names=["pitch GT [deg]"]), static=True)
    rec.log("plots/z/ground_truth", rr.SeriesLines(colors=[[44, 160, 44]], names=["z GT [m]"]), static=True)
    ix = idx(frames)
    rec.send_columns("plots/attitude/roll/ground_truth", indexes=ix, columns=rr.Scalars.columns(scalars=roll * deg))
    rec.send_columns("plots/attitude/pitch/ground_truth", indexes=ix, columns=rr.Scalars.columns(scalars=pitch * deg))
    rec.send_columns("plots/z/ground_truth", indexes=ix, columns=rr.Scalars.columns(scalars=z))

    if predictions is not None:
        summary.with_predictions = True
        _log_pose_predictions(rec, rr, poses, frames, ix, predictions, summary)

    # speed, power, cost of transport
    vel = getattr(reader, "velocity", None)
    if vel is not None:
        v = np.hypot(*np.asarray(vel, np.float64)[frames, :2].T)
    else:
        t = np.asarray(reader.timestamps, np.int64)[frames] * 1e-9
        v = np.hypot(*(np.gradient(poses[:, :2], t, axis=0).T)) if len(frames) > 1 else np.zeros(len(frames))
    rec.log("plots/energy/speed", rr.SeriesLines(colors=[[100, 100, 100]], names=["speed [m/s]"]), static=True)
    rec.send_columns("plots/energy/speed", indexes=ix, columns=rr.Scalars.columns(scalars=v))
    power = getattr(reader, "power", None)
    if power is not None:
        P = np.asarray(power, np.float64)[frames]
        rec.log("plots/energy/power", rr.SeriesLines(colors=[[214, 39, 40]], names=["power [W]"]), static=True)
        rec.send_columns("plots/energy/power", indexes=ix, columns=rr.Scalars.columns(scalars=P))
        if robot is not None and getattr(robot, "total_mass", 0) > 0:
            cot = cost_of_transport(P, float(robot.total_mass), v)
            rec.log("plots/energy/cot", rr.SeriesLines(colors=[[148, 103, 189]], names=["cost of transport P/(m g v)"]), static=True)
            rec.send_columns("plots/energy/cot", indexes=ix, columns=rr.Scalars.columns(scalars=cot))
    _log_sensors(rec, rr, reader, frames, ix)


def _log_sensors(rec, rr, reader, frames, ix) -> None:
    """The recorded sensors as time series (``plots/imu/{accel,gyro}/<axis>``, ``plots/joints/<name>``
    [deg], ``plots/foot_force/<i>`` [N, magnitude], ``plots/foot_contact/<i>`` [0/1]), the feet
    (``world/feet``: positions per frame coloured by contact) and the simulator's true trajectory
    (``world/trajectory/truth``, noise-free; the recorded one is the estimate)."""
    def series(path, values, name, color):
        rec.log(path, rr.SeriesLines(colors=[color], names=[name]), static=True)
        rec.send_columns(path, indexes=ix, columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))

    palette = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75], [227, 119, 194], [127, 127, 127]]
    imu = getattr(reader, "imu", None)
    if imu is not None:
        a = np.asarray(imu, np.float64)[frames]
        for i, ax in enumerate("xyz"):
            series(f"plots/imu/accel/{ax}", a[:, i], f"a{ax} [m/s²]", palette[i])
            series(f"plots/imu/gyro/{ax}", a[:, 3 + i], f"ω{ax} [rad/s]", palette[i])
    joints = getattr(reader, "joints", None)
    if joints is not None:
        J = np.asarray(joints, np.float64)[frames]
        names = list(getattr(reader, "joint_names", None) or [f"joint_{i}" for i in range(J.shape[1])])
        for i, name in enumerate(names[: J.shape[1]]):
            series(f"plots/joints/{_slug(name)}", np.degrees(J[:, i]), f"{name} [deg]", palette[i % len(palette)])
    ff = getattr(reader, "foot_force", None)
    if ff is not None:  # (N, F, 3) force per foot: its magnitude per foot
        F = np.asarray(ff, np.float64)[frames]
        F = np.linalg.norm(F, axis=-1) if F.ndim == 3 else (F if F.ndim == 2 else F[:, None])
        for i in range(F.shape[1]):
            series(f"plots/foot_force/{i}", F[:, i], f"foot {i} |F| [N]", palette[i % len(palette)])
    fc = getattr(reader, "foot_contact", None)
    if fc is not None:  # (N, F) stance: 1, swing: 0
        C = np.asarray(fc, bool)[frames]
        C = C if C.ndim == 2 else C[:, None]
        for i in range(C.shape[1]):
            series(f"plots/foot_contact/{i}", C[:, i].astype(np.float64), f"foot {i} in stance", palette[i % len(palette)])
        fp = getattr(reader, "foot_positions", None)
        if fp is not None:  # (N, F, 3) in the map (world) frame: the feet, green in stance, grey in swing
            P = np.asarray(fp, np.float64)[frames]
            if P.ndim == 3 and P.shape[1] == C.shape[1]:
                ok = np.isfinite(P).all(-1)
                cols = np.where(C[..., None], np.array([40, 220, 80], np.uint8), np.array([150, 150, 160], np.uint8))
                lens = ok.sum(1)
                rec.send_columns("world/feet", indexes=ix, columns=rr.Points3D.columns(
                    positions=P[ok].astype(np.float32), colors=cols[ok], radii=np.full(int(lens.sum()), 0.04, np.float32)).partition(lens.tolist()))
    truth = getattr(reader, "truth_poses", None)
    if truth is not None:
        tp = np.asarray(truth, np.float64)[frames]
        rec.log("world/trajectory/truth", rr.LineStrips3D([tp[:, :3]], colors=[[255, 255, 255]], radii=[0.012], labels=["true (simulator)"]),
                static=True)


#: Colours of the prediction sources (series and trajectories), in the order they are logged.
PREDICTION_COLORS = [(214, 39, 40), (148, 103, 189), (23, 190, 207), (140, 86, 75), (227, 119, 194), (188, 189, 34), (127, 127, 127)]


def tilt_error(roll_pred, pitch_pred, roll_gt, pitch_gt) -> np.ndarray:
    """Angle (rad) between the predicted and the true base z axes: the attitude error magnitude
    (yaw drops out, both poses share it). The z axis of ``Rz(yaw) Ry(pitch) Rx(roll)`` is
    ``Rz(yaw) (sin p cos r, -sin r, cos p cos r)``; NaN where an input is NaN."""

    def up(r, p):
        r, p = np.asarray(r, np.float64), np.asarray(p, np.float64)
        return np.stack([np.sin(p) * np.cos(r), -np.sin(r), np.cos(p) * np.cos(r)], -1)

    a, b = up(roll_pred, pitch_pred), up(roll_gt, pitch_gt)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def _log_pose_predictions(rec, rr, poses: np.ndarray, frames: np.ndarray, ix, predictions: Predictions, summary) -> None:
    """Every pose source: ``plots/attitude/{roll,pitch}/predicted/<source>``, ``plots/z/predicted/<source>``,
    errors ``plots/error/<source>/{roll,pitch,z,magnitude}`` (pred - GT, angles wrapped, in
    degrees; magnitude = :func:`tilt_error`), ``world/trajectory/predicted/<source>``; one
    ``send_columns`` per entity."""
    deg = 180.0 / np.pi
    z, roll, pitch = poses[:, 2], poses[:, 3], poses[:, 4]
    for i, pp in enumerate(predictions.poses):
        src, col = _slug(pp.source), [PREDICTION_COLORS[i % len(PREDICTION_COLORS)]]
        summary.pose_sources.append(pp.source)
        pr, pq, pz = (np.asarray(v, np.float64)[frames] for v in (pp.roll, pp.pitch, pp.z))
        series = {
            f"plots/attitude/roll/predicted/{src}": (pr * deg, f"roll {pp.source} [deg]"),
            f"plots/attitude/pitch/predicted/{src}": (pq * deg, f"pitch {pp.source} [deg]"),
            f"plots/z/predicted/{src}": (pz, f"z {pp.source} [m]"),
            f"plots/error/{src}/roll": (wrap_angle(pr - roll) * deg, f"{pp.source}: roll error (pred - GT) [deg]"),
            f"plots/error/{src}/pitch": (wrap_angle(pq - pitch) * deg, f"{pp.source}: pitch error (pred - GT) [deg]"),
            f"plots/error/{src}/z": (pz - z, f"{pp.source}: z error (pred - GT) [m]"),
            f"plots/error/{src}/magnitude": (tilt_error(pr, pq, roll, pitch) * deg, f"{pp.source}: tilt error [deg]"),
        }
        for path, (vals, label) in series.items():
            rec.log(path, rr.SeriesLines(colors=col, names=[label], widths=[2.0 if "/predicted/" in path else 1.0]), static=True)
            rec.send_columns(path, indexes=ix, columns=rr.Scalars.columns(scalars=vals))
        xyp = np.asarray(pp.xy, np.float64)[frames] if pp.xy is not None else poses[:, :2]
        traj = np.column_stack([xyp, pz])
        ok = np.isfinite(traj).all(axis=1)
        # a trajectory of its own only where it differs from the recorded one (else it is a copy
        # of it labelled "predicted")
        differs = bool(ok.any()) and float(np.abs(traj[ok] - poses[ok, :3]).max()) > 1e-3
        traj = traj[ok]
        if len(traj) > 1 and differs:
            label = f"predicted ({pp.method} v{pp.version}{f' on {pp.map}' if pp.map else ''})"
            rec.log(f"world/trajectory/predicted/{src}", rr.LineStrips3D([traj], colors=col, radii=[0.015], labels=[label]), static=True)


def _joints_for_robot(J: np.ndarray, reader, robot) -> np.ndarray:
    """Reorder the session's joint columns to the robot's joint order (names matched)."""
    names = list(getattr(reader, "joint_names", None) or [])
    rnames = list(robot.joint_names)
    if names and set(rnames) <= set(names):
        return J[:, [names.index(r) for r in rnames]]
    if J.shape[1] != len(rnames):
        raise ValueError(f"joints: expected {len(rnames)} columns for robot {robot.name!r}, found {J.shape[1]}")
    return J


def _annotation(rr, classes: list[TerrainClass]):
    return rr.AnnotationContext([rr.AnnotationInfo(id=c.id, label=c.name, color=c.color) for c in classes])


def _log_labels(rec, rr, reader, labels: LabelData | None, a, b, idx, summary) -> None:
    # the label vocabulary applies to every SegmentationImage of the recording (logged at the root)
    if labels is not None and labels.classes:
        rec.log("/", _annotation(rr, labels.classes), static=True)
        summary.n_label_classes = len(labels.classes)
        by_id = labels.class_by_id()
        tr = labels.transitions
        # the transition in force at frame a, and those inside [a, b)
        start = [t for t in tr if t[0] <= a][-1:]
        inside = [t for t in tr if a < t[0] < b]
        sel = [(max(f, a), c) for f, c in start + inside]
        if sel:
            fr = np.array([f for f, _ in sel], np.int64)
            texts = [f"frame {f}: {by_id[c].name if c in by_id else f'class {c}'}" for f, c in sel]
            rec.send_columns("log/transitions", indexes=idx(fr), columns=rr.TextLog.columns(text=texts, level=["INFO"] * len(texts)))
        summary.n_transitions = len(sel)
        if labels.footholds is not None and len(labels.footholds[0]):
            c, k = labels.footholds
            rec.log("world/labels/footholds", rr.Points3D(c.astype(np.float32), class_ids=k.astype(np.uint16), radii=np.full(len(c), 0.05, np.float32)), static=True)
    # the simulator's per-frame truth class, as transitions
    fc = reader.frame_truth_class() if hasattr(reader, "frame_truth_class") else None
    if fc is not None:
        names = list(getattr(reader, "truth_class_names", None) or [])
        c = np.asarray(fc)[a:b]
        change = np.concatenate([[0], np.nonzero(np.diff(c) != 0)[0] + 1])
        fr = (a + change).astype(np.int64)
        texts = [f"frame {f}: truth {names[v] if 0 <= v < len(names) else v}" for f, v in zip(fr.tolist(), c[change].tolist())]
        rec.send_columns("log/truth_transitions", indexes=idx(fr), columns=rr.TextLog.columns(text=texts, level=["DEBUG"] * len(texts)))


def _log_truth_world(rec, rr, reader, cfg: RerunLogConfig) -> None:
    wt = reader.world_truth() if hasattr(reader, "world_truth") else None
    if not wt:
        return
    hm = wt.get("support") if isinstance(wt, dict) else None
    if hm is None:
        return
    h = np.asarray(hm.elevation if hasattr(hm, "elevation") else hm, np.float32)
    stride = max(1, int(np.ceil(max(h.shape) / 256)))
    res = float(getattr(hm, "resolution", 0.1))
    center = tuple(getattr(hm, "center", (0.0, 0.0)))
    verts, tris, known = heightmap_mesh(h, res, center, stride)
    lo, hi = robust_range(verts[known, 2]) if known.any() else (-1.0, 1.0)
    cols = colorize(verts[:, 2], lo, hi, colormap_lut("turbo"))
    cols[~known] = (90, 90, 90)
    rec.log("world/truth_terrain", rr.Mesh3D(vertex_positions=verts, triangle_indices=tris, vertex_colors=cols,
                                             vertex_normals=vertex_normals(verts, tris)), static=True)


def _layer_getters(reader, predictions: Predictions | None):
    def sparse(kf):
        return reader.input_heightmap(kf)

    def gt(kf):
        return reader.ground_truth_heightmap(kf)

    def tsupport(kf):
        return reader.truth_support_heightmap(kf) if hasattr(reader, "truth_support_heightmap") else None

    get = {"sparse": sparse, "ground_truth": gt, "truth_support": tsupport}
    for mp in predictions.maps if predictions is not None else []:
        get[f"predicted/{_slug(mp.method)}"] = mp.support
    return get


def _present_map_layers(reader, kf_sel, cfg: RerunLogConfig, predictions) -> list[str]:
    """The entity names under ``maps/`` of the layers of ``cfg.map_layers`` this session has (judged
    on its first selected keyframe): ``predicted_support`` / ``support_error`` become
    ``predicted/<method>`` / ``error/<method>`` of every map method with a prediction."""
    if len(kf_sel) == 0:
        return []
    get = _layer_getters(reader, predictions)
    kf0 = int(kf_sel[0])
    methods = [_slug(mp.method) for mp in (predictions.maps if predictions is not None else []) if mp.n_support > 0]
    present = []
    for name in cfg.map_layers:
        if name == "predicted_support":
            present += [f"predicted/{m}" for m in methods]
        elif name == "support_error":
            present += [f"error/{m}" for m in methods]
        elif get[name](kf0) is not None:
            present.append(name)
    return present


def _elev(hm) -> np.ndarray | None:
    if hm is None:
        return None
    return np.asarray(hm.elevation if hasattr(hm, "elevation") else hm, np.float32)


def _log_keyframes(rec, rr, reader, kf_frames_all, kf_sel, idx, cfg, predictions, labels, layers, summary, prog, pool=None) -> None:
    if len(kf_sel) == 0:
        return
    get = _layer_getters(reader, predictions)
    turbo, diverging = colormap_lut("turbo"), colormap_lut("diverging")
    # one colour range for all height layers (comparable across keyframes and layers)
    probe = kf_sel[np.linspace(0, len(kf_sel) - 1, min(len(kf_sel), 16)).astype(int)]
    samples = [_elev(get["ground_truth"](int(k)))[::4, ::4] for k in probe]
    lo, hi = robust_range(np.stack(samples))
    err_span = 0.3  # m, the doc 000 evaluation threshold: errors beyond +-0.3 m saturate
    legend = (
        f"Keyframe maps (robot-centric, yaw- and gravity-aligned, seen from above: +x forward up, +y left to the left).\n\n"
        f"Heights relative to base_link, turbo colormap from {lo:.2f} m (blue) to {hi:.2f} m (red); black = unknown.\n"
        f"error/<method> = predicted/<method> - truth support (or ground truth), blue -{err_span} m .. white 0 .. red +{err_span} m."
    )
    rec.log("maps/legend", rr.TextDocument(legend, media_type="text/markdown"), static=True)

    mesh_kf = set()
    if cfg.max_meshes > 0:
        mesh_kf = set(kf_sel[np.unique(np.linspace(0, len(kf_sel) - 1, min(cfg.max_meshes, len(kf_sel))).astype(int))].tolist())
    mesh_layers = ["ground_truth"] + [m for m in layers if m.startswith("predicted/")]
    errors = [m for m in layers if m.startswith("error/")]
    # the layers a keyframe reads: those shown, ground truth (colour range, meshes) and what the errors need
    needed = list(dict.fromkeys(["ground_truth"] + [m for m in layers if m not in errors] + [f"predicted/{m[6:]}" for m in errors]
                                + (["truth_support"] if errors else [])))
    if mesh_kf:
        rec.log("world/terrain", rr.TransformAxes3D(axis_length=0.5), static=True)
    truth_classes_ = truth_classes(reader)
    seg_truth = hasattr(reader, "keyframe_truth_class") and bool(truth_classes_)
    if seg_truth:
        rec.log("maps/truth_class", _annotation(rr, truth_classes_), static=True)
    tri_logged: set[str] = set()
    poses = np.asarray(reader.poses, np.float64)
    s = cfg.segmentation_stride

    def one_keyframe(kf: int, f: int) -> dict:
        """Pictures, masks and meshes of one keyframe (pure; runs in worker threads: OpenCV and
        numpy release the GIL)."""
        maps = {m: get[m](kf) for m in needed}
        el = {m: _elev(h) for m, h in maps.items()}
        out: dict = {"blobs": {}, "seg_t": None, "seg_l": None, "mesh": {}}
        for m in layers:
            if m in errors:
                ref = el.get("truth_support") if el.get("truth_support") is not None else el.get("ground_truth")
                pred = el.get(f"predicted/{m[6:]}")
                if pred is None:  # not predicted at this keyframe: an all-unknown picture
                    out["blobs"][m] = _unknown_picture(el["ground_truth"].shape, cfg.jpeg_quality)
                    continue
                rgb = colorize(map_picture_view(pred - ref), -err_span, err_span, diverging)
            else:
                if el.get(m) is None:
                    if not m.startswith("predicted/"):
                        raise ValueError(f"keyframe {kf}: layer {m!r} is missing here but present at the first keyframe")
                    out["blobs"][m] = _unknown_picture(el["ground_truth"].shape, cfg.jpeg_quality)
                    continue
                rgb = colorize(map_picture_view(el[m]), lo, hi, turbo)
            out["blobs"][m] = encode_jpeg(rgb, cfg.jpeg_quality)
        if seg_truth:
            tc = reader.keyframe_truth_class(kf)
            if tc is not None:
                out["seg_t"] = np.ascontiguousarray(map_picture_view(np.asarray(tc, np.uint8))[::s, ::s])
        if labels is not None and labels.map_mask is not None:
            lm = labels.map_mask(kf)
            if lm is not None:
                out["seg_l"] = np.ascontiguousarray(map_picture_view(np.asarray(lm, np.uint8))[::s, ::s])
        if kf in mesh_kf:
            for m in mesh_layers:
                h = el.get(m)
                if h is None:  # an empty mesh: nothing stale shown at this keyframe's pose
                    out["mesh"][m] = (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), None, np.zeros((0, 3), np.float32))
                    continue
                hm = maps[m]
                verts, tris, known = heightmap_mesh(h, float(getattr(hm, "resolution", 0.1)), tuple(getattr(hm, "center", (0.0, 0.0))), cfg.mesh_stride)
                cols = colorize(verts[:, 2], lo, hi, turbo)
                cols[~known] = (90, 90, 90)
                out["mesh"][m] = (verts, cols, tris, vertex_normals(verts, tris))
        return out

    for start in range(0, len(kf_sel), cfg.batch):
        chunk = kf_sel[start : start + cfg.batch]
        fr = kf_frames_all[chunk]
        args = (chunk.tolist(), fr.tolist())
        results = list(pool.map(one_keyframe, *args)) if pool is not None else [one_keyframe(k, f) for k, f in zip(*args)]
        _send_keyframe_chunk(rec, rr, results, fr, idx, layers, mesh_layers, poses, tri_logged, summary)
        prog.step("keyframe maps", len(chunk))


def _send_keyframe_chunk(rec, rr, results, fr, idx, layers, mesh_layers, poses, tri_logged, summary) -> None:
    blobs = {m: [r["blobs"][m] for r in results] for m in layers}
    seg_t = [r["seg_t"] for r in results if r["seg_t"] is not None]
    seg_l = [r["seg_l"] for r in results if r["seg_l"] is not None]
    mesh_frames = [f for f, r in zip(fr.tolist(), results) if r["mesh"]]
    mesh_rows = {m: [(f, *r["mesh"][m]) for f, r in zip(fr.tolist(), results) if m in r["mesh"]] for m in mesh_layers}
    for m, rows in mesh_rows.items():
        for row in rows:
            if row[3] is not None and m not in tri_logged:
                # static: only the triangles (static components shadow temporal ones in rerun)
                rec.log(f"world/terrain/{m}", rr.Mesh3D.from_fields(triangle_indices=row[3]), static=True)
                tri_logged.add(m)
    ix = idx(fr)
    for m in layers:
        rec.send_columns(f"maps/{m}", indexes=ix, columns=rr.EncodedImage.columns(blob=blobs[m], media_type=["image/jpeg"] * len(blobs[m])))
        summary.n_map_images += len(blobs[m])
    if seg_t and len(seg_t) == len(fr):
        _send_segmentation(rec, rr, "maps/truth_class", ix, seg_t)
    if seg_l and len(seg_l) == len(fr):
        _send_segmentation(rec, rr, "maps/labels", ix, seg_l)
    if mesh_frames:
        mf = np.asarray(mesh_frames, np.int64)
        p = poses[mf]
        # robot-centric maps: origin at base_link, yaw-aligned, gravity-aligned
        q = rpy_to_quat_xyzw(np.zeros(len(mf)), np.zeros(len(mf)), p[:, 5])
        rec.send_columns("world/terrain", indexes=idx(mf), columns=rr.Transform3D.columns(translation=p[:, :3], quaternion=q))
        for m, rows in mesh_rows.items():
            if not rows:
                continue
            V = np.concatenate([r[1] for r in rows])
            C = np.concatenate([r[2] for r in rows])
            Nn = np.concatenate([r[4] for r in rows])
            rec.send_columns(
                f"world/terrain/{m}",
                indexes=idx(np.asarray([r[0] for r in rows], np.int64)),
                columns=rr.Mesh3D.columns(vertex_positions=V, vertex_colors=C, vertex_normals=Nn).partition([len(r[1]) for r in rows]),
            )
            summary.n_meshes += sum(len(r[1]) > 0 for r in rows)


_UNKNOWN_PICTURES: dict[tuple, bytes] = {}


def _unknown_picture(shape: tuple[int, int], quality: int) -> bytes:
    """A black (= unknown) map picture, for keyframes without a prediction."""
    key = (tuple(shape), quality)
    if key not in _UNKNOWN_PICTURES:
        _UNKNOWN_PICTURES[key] = encode_jpeg(np.zeros((*shape, 3), np.uint8), quality)
    return _UNKNOWN_PICTURES[key]


def _send_segmentation(rec, rr, path, ix, masks: list[np.ndarray]) -> None:
    h, w = masks[0].shape
    if any(mk.shape != (h, w) for mk in masks):
        raise ValueError(f"{path}: expected class masks of one shape {(h, w)}, found {sorted({mk.shape for mk in masks})}")
    fmt = rr.components.ImageFormat(width=w, height=h, channel_datatype="U8")
    buf = np.stack(masks).reshape(len(masks), -1)
    rec.send_columns(path, indexes=ix, columns=rr.SegmentationImage.columns(buffer=buf, format=[fmt] * len(masks)))


def _stored_path(reader, rel: str) -> Path | None:
    root = getattr(reader, "path", None)
    if root is None:
        return None
    p = Path(root) / rel
    return p if p.is_file() else None


def _image_bytes(reader, cam: str, m: int, quality: int) -> bytes:
    """JPEG bytes of an RGB image: the stored file itself when it is a JPEG, else re-encoded."""
    from terrainstudio.sessions import format as F

    fmt = str(getattr(reader.camera(cam), "rgb_format", "png")).lower()
    if fmt in ("jpg", "jpeg"):
        p = _stored_path(reader, F.image_path(cam, m, fmt))
        if p is not None:
            return p.read_bytes()
    return encode_jpeg(np.asarray(reader.image(cam, m), np.uint8), quality)


def _depth_png(reader, cam: str, m: int, depth_scale: float) -> bytes | None:
    """16-bit PNG bytes of a depth image in the camera's depth units (the stored file itself, or
    encoded from the metres the reader returns). None when the frame has no depth."""
    from terrainstudio.sessions import format as F

    if not getattr(reader.camera(cam), "has_depth", True):
        return None
    p = _stored_path(reader, F.depth_path(cam, m))
    if p is not None:
        return p.read_bytes()
    d = reader.depth(cam, m)
    if d is None:
        return None
    return encode_png(_depth_units(d, depth_scale))


def _depth_units(d: np.ndarray, depth_scale: float) -> np.ndarray:
    d = np.asarray(d, np.float32)
    u = np.where(np.isfinite(d) & (d > 0), np.round(d / depth_scale), 0)
    return np.clip(u, 0, 65535).astype(np.uint16)


def _log_camera(rec, rr, reader, cam: str, ms: np.ndarray, idx, cfg: RerunLogConfig, labels, summary, prog, pool=None) -> None:
    info = reader.camera(cam)
    base = f"world/robot/{_slug(cam)}"
    T = np.asarray(info.T_base_camera, np.float64)
    per_image = False
    if len(ms) and hasattr(reader, "camera_pose"):
        # tilting cameras (doc 004) record a transform per image: then those are logged (temporal;
        # a static transform would shadow them)
        Ts = np.stack([np.asarray(reader.camera_pose(cam, int(m)), np.float64) for m in ms])
        if not np.allclose(Ts, T[None], atol=1e-9):
            per_image = True
            cf_ = np.asarray(reader.camera_frames(cam), np.int64)
            rec.send_columns(base, indexes=idx(cf_[ms]), columns=rr.Transform3D.columns(translation=Ts[:, :3, 3], mat3x3=Ts[:, :3, :3]))
    if not per_image:
        rec.log(base, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
    rec.log(base, rr.Pinhole(image_from_camera=np.asarray(info.K, np.float64), resolution=[int(info.width), int(info.height)], camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.5), static=True)
    depth_scale = float(getattr(info, "depth_scale", 0.001) or 0.001)
    meter = 1.0 / depth_scale  # depth units per metre
    summary.images[cam] = 0
    summary.depth_images[cam] = 0
    if len(ms) == 0:
        return
    cf = np.asarray(reader.camera_frames(cam), np.int64)
    has_truth_class = hasattr(reader, "truth_image_class") and bool(truth_classes(reader))
    if has_truth_class:
        rec.log(f"{base}/truth_class", _annotation(rr, truth_classes(reader)), static=True)
    if hasattr(reader, "truth_holds"):
        rec.log(f"{base}/truth_holds", _annotation(rr, HOLD_CLASSES), static=True)
    if labels is not None and labels.hold_mask is not None:
        rec.log(f"{base}/holds", _annotation(rr, HOLD_CLASSES), static=True)
    mask_sources = [
        (sub, fn)
        for sub, fn in (
            ("truth_class", getattr(reader, "truth_image_class", None) if has_truth_class else None),
            ("truth_holds", getattr(reader, "truth_holds", None)),
            ("labels", labels.image_mask if labels is not None else None),
            ("holds", labels.hold_mask if labels is not None else None),
        )
        if fn is not None
    ]

    def load(m: int) -> dict:
        """Everything of image ``m`` (file reads and decodes: runs in worker threads)."""
        out = {"rgb": _image_bytes(reader, cam, m, cfg.jpeg_quality), "depth": None, "masks": {}}
        if cfg.depth == "encoded":
            out["depth"] = _depth_png(reader, cam, m, depth_scale)
        elif cfg.depth == "raw":
            d = reader.depth(cam, m)
            out["depth"] = None if d is None else _depth_units(d, depth_scale)
        for sub, fn in mask_sources:
            mk = fn(cam, m)
            if mk is not None:
                out["masks"][sub] = np.ascontiguousarray(np.asarray(mk, np.uint8))
        return out

    for start in range(0, len(ms), cfg.batch):
        chunk = ms[start : start + cfg.batch]
        fr = cf[chunk]
        items = chunk.tolist()
        res = list(pool.map(load, items)) if pool is not None else [load(m) for m in items]
        ix = idx(fr)
        rgb = [r["rgb"] for r in res]
        rec.send_columns(f"{base}/rgb", indexes=ix, columns=rr.EncodedImage.columns(blob=rgb, media_type=["image/jpeg"] * len(rgb)))
        summary.images[cam] += len(rgb)
        dfr = [f for f, r in zip(fr.tolist(), res) if r["depth"] is not None]
        dd = [r["depth"] for r in res if r["depth"] is not None]
        if dfr:
            dix = idx(np.asarray(dfr, np.int64))
            if cfg.depth == "encoded":
                cols = rr.EncodedDepthImage.columns(blob=dd, media_type=["image/png"] * len(dd), meter=[meter] * len(dd))
            else:
                h, w = dd[0].shape
                fmt = rr.components.ImageFormat(width=w, height=h, channel_datatype="U16")
                buf = np.stack(dd).reshape(len(dd), -1).view(np.uint8)
                cols = rr.DepthImage.columns(buffer=buf, format=[fmt] * len(dd), meter=[meter] * len(dd))
            rec.send_columns(f"{base}/depth", indexes=dix, columns=cols)
            summary.depth_images[cam] += len(dfr)
        for sub, _ in mask_sources:
            sfr = [f for f, r in zip(fr.tolist(), res) if sub in r["masks"]]
            if sfr:
                masks = [r["masks"][sub] for r in res if sub in r["masks"]]
                _send_segmentation(rec, rr, f"{base}/{sub}", idx(np.asarray(sfr, np.int64)), masks)
        prog.step(f"camera {cam}", len(chunk))


def _log_lidar(rec, rr, reader, a, b, idx, cfg: RerunLogConfig) -> None:
    lf = np.asarray(getattr(reader, "lidar_frames", None) if getattr(reader, "lidar_frames", None) is not None else [], np.int64)
    sel = np.nonzero((lf >= a) & (lf < b))[0][:: cfg.lidar_every]
    for start in range(0, len(sel), cfg.batch):
        chunk = lf[sel[start : start + cfg.batch]]
        scans = [reader.lidar_scan(int(f)) for f in chunk]
        keep = [i for i, s in enumerate(scans) if s is not None and len(s)]
        if not keep:
            continue
        P = np.concatenate([np.asarray(scans[i], np.float32)[:, :3] for i in keep])
        rec.send_columns(
            "world/robot/lidar",
            indexes=idx(chunk[keep]),
            columns=rr.Points3D.columns(positions=P, radii=np.full(len(P), 0.01, np.float32)).partition([len(scans[i]) for i in keep]),
        )
