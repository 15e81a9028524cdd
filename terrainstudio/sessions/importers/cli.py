"""``terrainstudio import bag | clouds | rgbd | dem | inspect``.

Each command prints where the session went (or, on bad input, one clear error line and exit
code 2 — never a traceback); long imports show a progress bar (rich, which comes with Typer).
Ctrl-C leaves no session behind (the writer renames its temporary folder only when done).
"""

from __future__ import annotations

import json
from contextlib import contextmanager
from pathlib import Path
from typing import List, Optional

import typer
from typing_extensions import Annotated

__all__ = ["register"]

import_app = typer.Typer(help="Import recordings (ROS1/ROS2 bags, MCAP, point-cloud files, RGB-D image folders, elevation rasters) as sessions.", no_args_is_help=True)

# the options every importer takes, defined once
OutFolder = Annotated[Path, typer.Option("--out", help="folder the session is written into")]
SessionName = Annotated[Optional[str], typer.Option("--name", help="session name (default: the input's name)")]
RobotModel = Annotated[str, typer.Option("--robot", help="robot model: tracked_flippers | jackal | husky | ...")]
Overwrite = Annotated[bool, typer.Option("--overwrite", help="replace an existing session of that name")]
NoProgress = Annotated[bool, typer.Option("--no-progress", help="no progress bar")]


@contextmanager
def _progress(enabled: bool):
    """A ``callable(stage, done, total)`` drawing one rich progress bar per stage."""
    if not enabled:
        yield None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn(), transient=False) as bar:
        tasks: dict[str, int] = {}

        def update(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(stage, total=max(total, 1))
            bar.update(tasks[stage], completed=done, total=max(total, 1))

        yield update


def _fail(exc: Exception) -> None:
    typer.echo(f"error: {exc}", err=True)
    raise typer.Exit(2)


def _run(fn, *args, bar: bool | None = None, says: bool = True, **kw):
    """Run importer ``fn`` (``bar``: True / False a progress bar or not, None: ``fn`` takes no
    ``progress``) and, with ``says``, print where the session went; importer errors exit 2, Ctrl-C 130."""
    from terrainstudio.sessions import SessionError

    from .errors import ImporterError

    try:
        if bar is None:
            path_out = fn(*args, **kw)
        else:
            with _progress(bar) as prog:
                path_out = fn(*args, progress=prog, **kw)
    except (ImporterError, SessionError, FileExistsError, ValueError) as exc:
        _fail(exc)
    except KeyboardInterrupt:
        typer.echo("interrupted: no session was written", err=True)
        raise typer.Exit(130)
    if says:
        typer.echo(f"session written: {path_out}")
        _echo_warnings(path_out)
    return path_out


def _echo_warnings(session) -> None:
    """Print the import's warnings (the manifest's ``source.warnings``) on stderr."""
    try:
        manifest = json.loads((Path(session) / "manifest.json").read_text())
    except (OSError, ValueError, TypeError):
        return
    for w in (manifest.get("source") or {}).get("warnings") or []:
        typer.echo(f"warning: {w}", err=True)


def _map_config(resolution, size, ceiling, statistic, keyframe_spacing, fill):
    from .maps import MapConfig

    return MapConfig(resolution=resolution, shape=(size, size), ceiling=None if ceiling is not None and ceiling <= 0 else ceiling, statistic=statistic, keyframe_spacing=keyframe_spacing, fill=fill)


@import_app.command("bag")
def bag_cmd(
    path: Path = typer.Argument(..., help="ROS1 .bag, ROS2 bag folder, or .mcap / .db3 file"),
    out: OutFolder = ...,
    config: Optional[Path] = typer.Option(None, "--config", help="topics.yaml (see docs/IMPORT.md); options below override it"),
    name: SessionName = None,
    robot: Optional[str] = typer.Option(None, "--robot", help="robot model: tracked_flippers | jackal | husky | ... (default: husky / jackal when a topic names one, else tracked_flippers)"),
    cloud_topic: Optional[List[str]] = typer.Option(None, "--cloud-topic", help="sensor_msgs/PointCloud2 topic (repeatable)"),
    odom_topic: Optional[str] = typer.Option(None, "--odom-topic", help="nav_msgs/Odometry topic"),
    imu_topic: Optional[str] = typer.Option(None, "--imu-topic", help="sensor_msgs/Imu topic"),
    image_topic: Optional[List[str]] = typer.Option(None, "--image-topic", help="Image / CompressedImage topic (repeatable)"),
    camera_info_topic: Optional[List[str]] = typer.Option(None, "--camera-info-topic", help="CameraInfo topic (repeatable)"),
    joint_topic: Optional[str] = typer.Option(None, "--joint-topic", help="sensor_msgs/JointState topic"),
    gps_topic: Optional[str] = typer.Option(None, "--gps-topic", help="sensor_msgs/NavSatFix topic (a signal and the georeference; --pose-source gps: the positions)"),
    depth_pair: Optional[List[str]] = typer.Option(None, "--depth-pair", help="DEPTH_TOPIC=COLOUR_TOPIC: attach a depth stream to a colour camera ('DEPTH_TOPIC=' for a depth-only camera; repeatable)"),
    pose_source: Optional[str] = typer.Option(None, "--pose-source", help="odom | tf | fused (odometry translation + IMU heading) | gps (NavSatFix positions + IMU heading) | auto (fused when odometry and an IMU are present)"),
    map_frame: Optional[str] = typer.Option(None, "--map-frame", help="tf world frame (pose source tf)"),
    base_frame: Optional[str] = typer.Option(None, "--base-frame", help="tf robot body frame"),
    imu_mount_rpy: Optional[str] = typer.Option(None, "--imu-mount-rpy", help="IMU rotation in base_link 'roll,pitch,yaw' rad (else tf)"),
    imu_mount: Optional[str] = typer.Option(None, "--imu-mount", help="'auto': without --imu-mount-rpy and tf, estimate the IMU mounting from gravity and the robot's accelerations (see import inspect); 'tf' (default): else identity"),
    frame_rate: Optional[float] = typer.Option(None, "--frame-rate", help="thin frames to at most this rate [Hz]"),
    keyframe_spacing: Optional[float] = typer.Option(None, "--keyframe-spacing", help="metres of path between keyframes"),
    overwrite: Overwrite = False,
    no_progress: NoProgress = False,
) -> None:
    """Import a ROS1 / ROS2 bag or an MCAP file (clouds, odometry fused with the IMU, tf, GPS, images, joints)."""
    from .bag import BagImportConfig
    from .errors import ImporterError

    try:
        cfg = BagImportConfig.from_yaml(config) if config else BagImportConfig()
        for key, val in (("imu_mount", imu_mount), ("name", name), ("robot", robot), ("odom_topic", odom_topic), ("imu_topic", imu_topic), ("joint_topic", joint_topic), ("gps_topic", gps_topic), ("pose_source", pose_source), ("map_frame", map_frame), ("base_frame", base_frame), ("frame_rate_hz", frame_rate)):
            if val is not None:
                setattr(cfg, key, val)
        for key, val in (("cloud_topics", cloud_topic), ("image_topics", image_topic), ("camera_info_topics", camera_info_topic)):
            if val:
                setattr(cfg, key, list(val))
        if imu_mount_rpy is not None:
            try:
                cfg.imu_mount_rpy = [float(v) for v in imu_mount_rpy.split(",")]
            except ValueError:
                raise ImporterError(f"--imu-mount-rpy: expected 'roll,pitch,yaw' in rad, found {imu_mount_rpy!r}") from None
        for pair in depth_pair or []:
            if "=" not in pair:
                raise ImporterError(f"--depth-pair: expected DEPTH_TOPIC=COLOUR_TOPIC, found {pair!r}")
            d, c = pair.split("=", 1)
            cfg.depth_pairs[d] = c or None
        if keyframe_spacing is not None:
            cfg.map.keyframe_spacing = keyframe_spacing
        cfg.check()
    except ImporterError as exc:
        _fail(exc)
    from .bag import import_bag

    _run(import_bag, path, out, cfg, overwrite=overwrite, bar=not no_progress)


@import_app.command("clouds")
def clouds_cmd(
    folder: Path = typer.Argument(..., help="folder of .pcd / .ply / .las / .laz / .bin (KITTI) files, or one file"),
    out: OutFolder = ...,
    poses: Optional[Path] = typer.Option(None, "--poses", help="poses CSV (file,t,x,y,z,roll,pitch,yaw | ...,qx,qy,qz,qw), a trajectory file (TUM, KITTI poses.txt, Open3D trajectory.log, 4x4 per line / block) or a folder of per-scan <stem>.txt; none = one scan at the origin (.bin / .pcd) or a map-frame survey"),
    pose_format: str = typer.Option("auto", "--pose-format", help="auto | csv | tum | xyzq | kitti | matrix_line | log | matrix_block"),
    up: str = typer.Option("z", "--up", help="up axis of the pose file's world: z | y | -y (KITTI / Open3D camera worlds: -y)"),
    sensor_axes: str = typer.Option("flu", "--sensor-axes", help="the clouds' sensor frame: flu (lidar: x forward, z up) | rdf (camera optical: x right, y down, z forward)"),
    frame_period: float = typer.Option(0.1, "--frame-period", help="seconds between frames when the poses have no times"),
    georef_from: Optional[Path] = typer.Option(None, "--georef-from", help="a session imported with GPS: place this survey (UTM metres of its zone, e.g. an aerial LAS / LAZ) in that run's map frame"),
    name: SessionName = None,
    robot: RobotModel = "tracked_flippers",
    extrinsics: Optional[str] = typer.Option(None, "--extrinsics", help="sensor pose in base_link 'x,y,z,roll,pitch,yaw'"),
    world_frame: bool = typer.Option(False, "--world-frame", help="clouds are already in the map frame"),
    classes: Optional[List[int]] = typer.Option(None, "--class", help="LAS classification codes to keep (repeatable; 2 = ground)"),
    resolution: float = typer.Option(0.1, "--resolution", help="keyframe cell size [m]"),
    size: int = typer.Option(256, "--size", help="keyframe map cells per side"),
    ceiling: float = typer.Option(2.0, "--ceiling", help="drop points this far above base_link [m] (<= 0: keep all)"),
    statistic: str = typer.Option("max", "--statistic", help="DEM cell value: max | mean | upper"),
    keyframe_spacing: float = typer.Option(1.0, "--keyframe-spacing"),
    fill: Optional[str] = typer.Option(None, "--fill", help="fill small ground-truth holes: linear | plane"),
    overwrite: Overwrite = False,
    no_progress: NoProgress = False,
) -> None:
    """Import point-cloud files with poses (CSV, TUM, KITTI, Open3D log, 4x4), one scan, or a map-frame survey such as LAS."""
    from .clouds import import_clouds
    from .errors import ImporterError

    try:
        ext = [float(v) for v in extrinsics.split(",")] if extrinsics else None
        if ext is not None and len(ext) != 6:
            raise ValueError
    except ValueError:
        _fail(ImporterError(f"--extrinsics: expected 'x,y,z,roll,pitch,yaw', found {extrinsics!r}"))
    georef = None
    try:
        mc = _map_config(resolution, size, ceiling, statistic, keyframe_spacing, fill).check()
        if georef_from is not None:
            georef = _georef_of(georef_from)
    except ImporterError as exc:
        _fail(exc)
    _run(import_clouds, folder, out, poses=poses, name=name, robot=robot, extrinsics=ext, world_frame=world_frame,
         classes=list(classes) if classes else None, map_config=mc, overwrite=overwrite, bar=not no_progress,
         pose_format=pose_format, up=up, sensor_axes=sensor_axes, frame_period_s=frame_period, georef=georef)


def _georef_of(session: Path) -> dict:
    """The georeference of an imported session (``source.georeference`` of its manifest)."""
    from .errors import ImporterError

    try:
        manifest = json.loads((Path(session) / "manifest.json").read_text())
    except (OSError, ValueError) as exc:
        raise ImporterError(f"--georef-from {session}: expected a session folder with a manifest.json, found {type(exc).__name__}: {exc}") from None
    g = (manifest.get("source") or {}).get("georeference")
    if not g:
        raise ImporterError(f"--georef-from {session}: expected a session imported with GPS (source.georeference), found none")
    return g


@import_app.command("dem")
def dem_cmd(
    file: Path = typer.Argument(..., help="GeoTIFF / TIFF, or an 8/16-bit elevation image"),
    out: OutFolder = ...,
    resolution: Optional[float] = typer.Option(None, "--resolution", help="cell size [m] (GeoTIFF: from its tags)"),
    height_range: Optional[float] = typer.Option(None, "--height-range", help="metres spanned by the pixel range (images; else from a _<N>cm file name)"),
    min_height: float = typer.Option(0.0, "--min-height", help="height of pixel value 0 [m]"),
    unknown_value: Optional[float] = typer.Option(None, "--unknown-value", help="pixel value meaning unknown (images: 0)"),
    z_scale: float = typer.Option(1.0, "--z-scale", help="multiply heights (e.g. 0.3048 for feet)"),
    name: SessionName = None,
    robot: RobotModel = "tracked_flippers",
    overwrite: Overwrite = False,
    no_progress: NoProgress = False,
) -> None:
    """Import one elevation raster as a one-frame session (to view and label its map)."""
    from .raster import import_dem

    _run(import_dem, file, out, resolution=resolution, height_range=height_range, min_height=min_height,
         unknown_value=unknown_value, z_scale=z_scale, name=name, robot=robot, overwrite=overwrite, bar=not no_progress)


@import_app.command("rgbd")
def rgbd_cmd(
    folder: Path = typer.Argument(..., help="RGB-D folder: rgb/ + depth/ (or color/, colour/, image/), TUM (rgb.txt, depth.txt), or with --associations"),
    out: OutFolder = ...,
    colour_dir: Optional[str] = typer.Option(None, "--colour-dir", help="colour image sub-folder (default: rgb / color / colour / image)"),
    depth_dir: Optional[str] = typer.Option(None, "--depth-dir", help="depth image sub-folder (default: depth)"),
    associations: Optional[Path] = typer.Option(None, "--associations", help="association file: t_rgb rgb/x.png t_depth depth/x.png a line (TUM associate.py)"),
    depth_format: str = typer.Option("auto", "--depth-format", help="tum (/5000) | mm (/1000) | sun (SUN RGB-D bit rotation, mm) | nyu_raw (NYU raw disparity) | scale (--depth-scale) | auto"),
    depth_scale: Optional[float] = typer.Option(None, "--depth-scale", help="metres per depth unit (depth format scale)"),
    intrinsics: Optional[Path] = typer.Option(None, "--intrinsics", help="intrinsics file: fx fy cx cy | 3x3 | JSON (fx.., K, Open3D intrinsic_matrix) | ROS calibration YAML"),
    fx: Optional[float] = typer.Option(None, "--fx"),
    fy: Optional[float] = typer.Option(None, "--fy"),
    cx: Optional[float] = typer.Option(None, "--cx"),
    cy: Optional[float] = typer.Option(None, "--cy"),
    poses: Optional[Path] = typer.Option(None, "--poses", help="camera poses: TUM groundtruth.txt, xyzq, KITTI, 4x4, Open3D log, CSV, or a folder of per-image files"),
    pose_format: str = typer.Option("auto", "--pose-format"),
    up: str = typer.Option("z", "--up", help="up axis of the poses' world: z | y | -y"),
    tilt: Optional[float] = typer.Option(None, "--tilt", help="camera tilt [deg] for all images when there are no poses (with poses it is derived)"),
    every: int = typer.Option(1, "--every", help="keep every n-th image pair"),
    name: SessionName = None,
    robot: RobotModel = "tracked_flippers",
    overwrite: Overwrite = False,
    no_progress: NoProgress = False,
) -> None:
    """Import colour + depth image pairs (TUM, Kinect millimetres, SUN RGB-D, NYU) as a one-camera session."""
    from .rgbd import import_rgbd

    _run(import_rgbd, folder, out, colour_dir=colour_dir, depth_dir=depth_dir, associations=associations, depth_format=depth_format,
         depth_scale=depth_scale, intrinsics=intrinsics, fx=fx, fy=fy, cx=cx, cy=cy, poses=poses, pose_format=pose_format, up=up,
         tilt_deg=tilt, every=every, name=name, robot=robot, overwrite=overwrite, bar=not no_progress)


@import_app.command("inspect")
def inspect_cmd(
    path: Path = typer.Argument(..., help="ROS1 .bag, ROS2 bag folder, or .mcap / .db3 file"),
    as_json: bool = typer.Option(False, "--json", help="print JSON"),
) -> None:
    """List topics, message types, counts, rates and frame ids (to write a topics.yaml)."""
    from .bag import inspect_bag

    info = _run(inspect_bag, path, says=False)
    if as_json:
        typer.echo(json.dumps(info, indent=1))
        return
    typer.echo(f"{info['path']}  ({info['format']}, {info['duration_s']:.1f} s, {info['messages']} messages)")
    w = max([len(t["topic"]) for t in info["topics"]] + [5])
    wt = max([len(t["type"] or "?") for t in info["topics"]] + [4])
    typer.echo(f"{'topic':<{w}}  {'type':<{wt}}  {'count':>7}  {'rate Hz':>8}  {'frame_id':<16}  option")
    opt = {"cloud": "--cloud-topic", "odom": "--odom-topic", "imu": "--imu-topic", "image": "--image-topic", "camera_info": "--camera-info-topic", "joint": "--joint-topic", "gps": "--gps-topic", "tf": "(tf)"}
    for t in info["topics"]:
        rate = f"{t['rate_hz']:.2f}" if t["rate_hz"] else "-"
        use = opt.get(t["role"], "not imported")
        if t.get("encoding") in ("16UC1", "32FC1") or "compresseddepth" in str(t.get("encoding")).lower():
            use += f" (depth {t['encoding']})"
        typer.echo(f"{t['topic']:<{w}}  {(t['type'] or '?'):<{wt}}  {t['count']:>7}  {rate:>8}  {(t['frame_id'] or '-'):<16}  {use}")
    est = info.get("imu_mount_estimate")
    if est is not None:
        r, p_, y = est["rpy"]
        typer.echo(f"IMU mounting estimate ({est['imu_topic']}, frame {est['imu_frame'] or '-'}): --imu-mount-rpy {r:.4f},{p_:.4f},{y:.4f}" + ("" if est["yaw_observable"] else " (yaw unobservable, 0 assumed)") + " -- used by --imu-mount auto when tf gives none")
        typer.echo(f"  {est['note']}")


def register(app: typer.Typer) -> None:
    """Add the ``import`` sub-command group to the ``terrainstudio`` app."""
    app.add_typer(import_app, name="import")
