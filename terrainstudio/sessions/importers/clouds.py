"""Import a folder of point-cloud files (PCD / PLY via open3d, LAS / LAZ via laspy, KITTI ``.bin``)
with a poses CSV into a session.

Poses CSV (one row per cloud file; an optional header row; ``#`` comments)::

    file,t,x,y,z,roll,pitch,yaw          # 8 columns: t in s, angles in rad
    file,t,x,y,z,qx,qy,qz,qw             # 9 columns: quaternion in ROS order

``file`` is relative to the cloud folder. The pose is base_link in the map at ``t``; the cloud is in
the sensor frame, which is base_link unless ``extrinsics`` (the sensor pose in base_link) is given,
or already in the map frame with ``world_frame=True``.

Without a poses CSV the clouds are taken as one map-frame survey (airborne / mobile-mapping LAS,
a merged SLAM map): one frame at the centre of the points, one keyframe whose sparse input and
ground truth are the DEM of all points.
"""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import ImporterError
from .geometry import OPTICAL_FORWARD, invert, pose_from_transform, transform_from_pose, transform_from_xyz_quat
from .maps import MapConfig, ScanAccumulator, keyframe_maps, select_keyframes
from .georef import map_from_utm
from .posefiles import natural_key, pair_poses, read_pose_file, up_axis_rotation

__all__ = ["CLOUD_SUFFIXES", "read_cloud", "read_poses_csv", "import_clouds"]

CLOUD_SUFFIXES = (".pcd", ".ply", ".las", ".laz", ".bin")
Progress = Callable[[str, int, int], None]


def _text_header(path: Path, end_token: bytes, limit: int = 64 * 1024) -> list[str]:
    with open(path, "rb") as f:
        head = f.read(limit)
    stop = head.find(end_token)
    if stop < 0:
        return []
    return head[:stop].decode("ascii", "replace").splitlines()


def _check_fields(path: Path) -> None:
    """PCD / PLY: read the header and name the fields when x / y / z are missing."""
    suf = path.suffix.lower()
    if suf == ".pcd":
        lines = _text_header(path, b"\nDATA")
        fields = next((ln.split()[1:] for ln in lines if ln.upper().startswith("FIELDS")), None)
        if fields is None:
            raise ImporterError(f"{path}: expected a PCD header with a FIELDS line, found none")
    else:
        lines = _text_header(path, b"end_header")
        if not lines or not lines[0].strip().startswith("ply"):
            raise ImporterError(f"{path}: expected a PLY file (starting with 'ply'), found another format")
        fields, in_vertex = [], False
        for ln in lines:
            parts = ln.split()
            if parts[:1] == ["element"]:
                in_vertex = len(parts) > 1 and parts[1] == "vertex"
            elif parts[:1] == ["property"] and in_vertex:
                fields.append(parts[-1])
    missing = [n for n in ("x", "y", "z") if n not in fields]
    if missing:
        raise ImporterError(f"{path}: expected point fields x, y, z, found fields {fields} (missing {missing})")


def read_cloud(path, classes: list[int] | None = None) -> np.ndarray:
    """One cloud file -> ``(P, 4)`` float64 x, y, z, intensity (NaN where the format has none).

    Args:
        path: ``.pcd`` / ``.ply`` (open3d), ``.las`` / ``.laz`` (laspy), ``.bin`` (KITTI float32
            x, y, z, intensity).
        classes: LAS only: keep points of these classification codes (e.g. ``[2]`` = ground).
    """
    p = Path(path)
    suf = p.suffix.lower()
    if not p.is_file():
        raise ImporterError(f"{p}: expected a point-cloud file, found no such file")
    if suf in (".pcd", ".ply"):
        import open3d as o3d

        _check_fields(p)
        pc = o3d.io.read_point_cloud(str(p))
        xyz = np.asarray(pc.points, np.float64)
        if len(xyz) == 0:
            raise ImporterError(f"{p}: expected points, found none that open3d could read")
        out = np.full((len(xyz), 4), np.nan)
        out[:, :3] = xyz
    elif suf in (".las", ".laz"):
        import laspy

        try:
            las = laspy.read(str(p))
        except Exception as exc:
            raise ImporterError(f"{p}: expected a readable LAS/LAZ file, found an error: {exc}") from None
        keep = slice(None)
        if classes is not None:
            keep = np.isin(np.asarray(las.classification), np.asarray(classes))
        out = np.column_stack([np.asarray(las.x)[keep], np.asarray(las.y)[keep], np.asarray(las.z)[keep], np.asarray(las.intensity, np.float64)[keep]])
    elif suf == ".bin":
        size = p.stat().st_size
        if size % 16:
            raise ImporterError(f"{p}: expected a KITTI .bin of float32 (x, y, z, intensity) records of 16 bytes, found {size} bytes (not a multiple of 16)")
        out = np.fromfile(p, np.float32).reshape(-1, 4).astype(np.float64)
    else:
        raise ImporterError(f"{p}: expected a cloud file with suffix {CLOUD_SUFFIXES}, found {p.suffix!r}")
    good = np.isfinite(out[:, :3]).all(1)
    return out[good]


def read_poses_csv(path) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Poses CSV -> ``(files, t_ns (N,), poses (N, 6))``, sorted by time.

    Raises:
        ImporterError: naming the line on a wrong column count, a non-number, or repeated times.
    """
    p = Path(path)
    if not p.is_file():
        raise ImporterError(f"{p}: expected a poses CSV, found no such file")
    files, rows = [], []
    ncols = None
    with open(p, newline="") as f:
        for lineno, row in enumerate(csv.reader(f), 1):
            row = [c.strip() for c in row]
            if not row or not any(row) or row[0].startswith("#"):
                continue
            if ncols is None and not _is_number(row[1] if len(row) > 1 else ""):
                if len(row) not in (8, 9):
                    raise ImporterError(f"{p}: line {lineno} (header): expected 8 columns (file,t,x,y,z,roll,pitch,yaw) or 9 (file,t,x,y,z,qx,qy,qz,qw), found {len(row)}")
                ncols = len(row)
                continue
            if len(row) not in (8, 9) or (ncols is not None and len(row) != ncols):
                want = f"{ncols}" if ncols else "8 (file,t,x,y,z,roll,pitch,yaw) or 9 (file,t,x,y,z,qx,qy,qz,qw)"
                raise ImporterError(f"{p}: line {lineno}: expected {want} columns, found {len(row)}")
            ncols = len(row)
            try:
                vals = [float(v) for v in row[1:]]
            except ValueError:
                raise ImporterError(f"{p}: line {lineno}: expected numbers after the file name, found {row[1:]}") from None
            if not np.all(np.isfinite(vals)):
                raise ImporterError(f"{p}: line {lineno}: expected finite numbers, found {row[1:]}")
            files.append(row[0])
            rows.append(vals)
    if not rows:
        raise ImporterError(f"{p}: expected at least one pose row, found none")
    a = np.asarray(rows)
    t = np.round(a[:, 0] * 1e9).astype(np.int64)
    if ncols == 9:
        poses = pose_from_transform(transform_from_xyz_quat(a[:, 1:4], a[:, 4:8]))
    else:
        poses = a[:, 1:7]
    order = np.argsort(t, kind="stable")
    t, poses = t[order], poses[order]
    files = [files[i] for i in order]
    if np.any(np.diff(t) <= 0):
        i = int(np.argmax(np.diff(t) <= 0))
        raise ImporterError(f"{p}: column t: expected distinct times, found {t[i + 1] * 1e-9} s twice ({files[i]}, {files[i + 1]})")
    return files, t, poses


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


SENSOR_SCAN_SUFFIXES = (".bin", ".pcd")  # formats of single sensor scans (KITTI velodyne, PCL)


def pcd_viewpoint(path) -> np.ndarray | None:
    """The ``VIEWPOINT tx ty tz qw qx qy qz`` of a PCD header as ``T_world_sensor (4, 4)``, or None
    when absent or the identity (PCL's default)."""
    lines = _text_header(Path(path), b"\nDATA")
    vp = next((ln.split()[1:] for ln in lines if ln.upper().startswith("VIEWPOINT")), None)
    if vp is None or len(vp) != 7:
        return None
    try:
        v = [float(x) for x in vp]
    except ValueError:
        return None
    if np.allclose(v, [0, 0, 0, 1, 0, 0, 0]):
        return None
    return transform_from_xyz_quat(v[:3], [v[4], v[5], v[6], v[3]])


def range_filter(pts: np.ndarray, cfg: MapConfig, counts: dict) -> np.ndarray:
    """Drop points nearer than ``min_range`` (the robot itself; also the (0, 0, 0) padding of
    KITTI / PCD scans, counted apart) or beyond ``max_range``."""
    rng = np.linalg.norm(pts[:, :3], axis=1)
    keep = rng >= cfg.min_range
    if cfg.max_range is not None:
        keep &= rng <= cfg.max_range
    counts["points_at_origin_dropped"] += int(np.count_nonzero(np.all(pts[:, :3] == 0, axis=1) & ~keep))
    counts["points_dropped_by_range"] += int(np.count_nonzero(~keep))
    return pts[keep]


def _cloud_paths(src: Path) -> list[Path]:
    if src.is_file():
        return [src]
    paths = sorted((fp for fp in src.iterdir() if fp.suffix.lower() in CLOUD_SUFFIXES), key=lambda q: natural_key(q.name))
    if not paths:
        raise ImporterError(f"{src}: expected cloud files {CLOUD_SUFFIXES}, found none")
    return paths


def import_clouds(
    folder,
    out_dir,
    poses=None,
    name: str | None = None,
    robot: str = "tracked_flippers",
    extrinsics: list[float] | None = None,
    world_frame: bool = False,
    classes: list[int] | None = None,
    map_config: MapConfig | None = None,
    progress: Progress | None = None,
    overwrite: bool = False,
    pose_format: str = "auto",
    up: str = "z",
    sensor_axes: str = "flu",
    frame_period_s: float = 0.1,
    georef: dict | None = None,
) -> Path:
    """Import cloud files (+ poses) into ``<out_dir>/<name>``.

    Args:
        folder: folder of cloud files, or one cloud file.
        out_dir: where the session goes.
        poses: a poses CSV (base_link poses, see the module docstring), a trajectory file
            (``posefiles.py``: TUM, KITTI, Open3D log, 4 x 4 per line / block: the sensor's poses),
            or a folder of per-scan pose files; None = a single sensor scan (``.bin`` / ``.pcd``:
            at the sensor origin, or the PCD VIEWPOINT) or a map-frame survey.
        extrinsics: ``[x, y, z, roll, pitch, yaw]`` of the sensor in base_link.
        world_frame: the clouds are already in the map frame (with poses).
        classes: LAS classification codes to keep (e.g. ``[2]`` ground).
        map_config: keyframe heightmap settings.
        progress: ``callable(stage, done, total)``.
        pose_format: of ``poses`` (``posefiles.POSE_FORMATS``; ``auto`` from its shape).
        up: the pose file's world up axis (``z``, ``y``, ``-y``), turned to z up.
        sensor_axes: ``flu`` (x forward, y left, z up, a lidar) or ``rdf`` (x right, y down, z
            forward: a camera / depth sensor's optical frame) for the sensor frame of the clouds.
        frame_period_s: time between frames when the pose file has no times.
        georef: a run's georeference (``source.georeference`` of a session imported with GPS):
            the clouds (a survey, e.g. an aerial LAS / LAZ in metres of the same UTM zone) are
            moved into that run's map frame, so the survey lies under the run.

    Returns:
        the session folder; ``source.counts`` holds ``points_at_origin_dropped`` and
        ``source.warnings`` the clouds left out or merged without poses.
    """
    from terrainstudio.sessions import SessionWriter

    cfg = (map_config or MapConfig()).check()
    src = Path(folder)
    if not src.exists():
        raise ImporterError(f"{src}: expected a folder of cloud files, found no such path")
    if extrinsics is not None and len(extrinsics) != 6:
        raise ImporterError(f"extrinsics: expected [x, y, z, roll, pitch, yaw], found {extrinsics}")
    if georef is not None and poses is not None:
        raise ImporterError("georef: expected a survey without --poses (aerial scans in UTM), found --poses as well")
    if sensor_axes not in ("flu", "rdf"):
        raise ImporterError(f"--sensor-axes: expected flu or rdf, found {sensor_axes!r}")
    T_bs = transform_from_pose(np.asarray(extrinsics, float)) if extrinsics is not None else np.eye(4)
    if sensor_axes == "rdf":
        T_bs = T_bs @ OPTICAL_FORWARD
    R_up = up_axis_rotation(up)
    warnings: list[str] = []
    counts = {"points_at_origin_dropped": 0, "points_dropped_by_range": 0}
    paths = _cloud_paths(src)
    mode = "survey"
    pose_fmt = None
    if poses is not None:
        paths, t, T_in, is_base = pair_poses(src, poses, paths, pose_format, frame_period_s, warnings)
        pose_fmt = "csv" if is_base else read_pose_file(poses, pose_format).fmt if not Path(poses).is_dir() else "folder"
        T_in = R_up @ T_in
        T_wb = T_in if is_base else T_in @ invert(T_bs)
        pose = pose_from_transform(T_wb)
        mode = "map" if world_frame else "sensor"
    elif len(paths) == 1 and paths[0].suffix.lower() in SENSOR_SCAN_SUFFIXES and not world_frame and georef is None:
        mode = "sensor origin"
        vp = pcd_viewpoint(paths[0]) if paths[0].suffix.lower() == ".pcd" else None
        # the robot at (0, 0, 0), level (the sensor where the extrinsics put it), or at the PCD's VIEWPOINT
        T_wb = (R_up @ vp @ invert(T_bs))[None] if vp is not None else np.eye(4)[None]
        if vp is not None:
            warnings.append(f"{paths[0].name}: placed at its PCD VIEWPOINT {pose_from_transform(vp).round(4).tolist()} (x, y, z, roll, pitch, yaw)")
        t = np.array([0], np.int64)
        pose = pose_from_transform(T_wb)
    else:
        sensor_like = [fp.name for fp in paths if fp.suffix.lower() in SENSOR_SCAN_SUFFIXES]
        if len(paths) > 1 and sensor_like:
            warnings.append(f"{len(paths)} cloud files of {src.name} merged without poses into one map-frame survey: scans of a moving sensor "
                            f"({', '.join(sensor_like[:3])}{' ...' if len(sensor_like) > 3 else ''}) do not line up without their poses; give --poses")
        t = pose = None
    session_name = name or (src.stem if src.is_file() else src.name)

    with SessionWriter(out_dir, session_name, robot=robot, description=f"imported from {src.name}", overwrite=overwrite) as w:
        n_points = 0
        if pose is not None:
            w.set_frames(t, pose)
            acc = ScanAccumulator(pose[0, :3])
            T_wb = transform_from_pose(pose)
            for k, fp in enumerate(paths):
                pts = read_cloud(fp, classes)
                if mode == "map":
                    Tbw = invert(T_wb[k])
                    p_base = pts[:, :3] @ Tbw[:3, :3].T + Tbw[:3, 3]
                else:
                    pts = range_filter(pts, cfg, counts)
                    p_base = pts[:, :3] @ T_bs[:3, :3].T + T_bs[:3, 3]
                p_world = p_base @ T_wb[k, :3, :3].T + T_wb[k, :3, 3]
                acc.add(int(t[k]), p_world, robot_z=float(pose[k, 2]))
                w.add_lidar_scan(k, np.column_stack([p_base, pts[:, 3]]).astype(np.float32))
                n_points += len(pts)
                if progress is not None:
                    progress("clouds", k + 1, len(paths))
            kfs = select_keyframes(t, pose, cfg)
        else:
            clouds = []
            for k, fp in enumerate(paths):
                c = read_cloud(fp, classes)
                if georef is not None:
                    c[:, :3] = map_from_utm(georef, c[:, 0], c[:, 1], c[:, 2])
                clouds.append(c)
                if progress is not None:
                    progress("clouds", k + 1, len(paths))
            allp = np.concatenate(clouds)
            if len(allp) == 0:
                raise ImporterError(f"{src}: expected points{' of classes ' + str(classes) if classes else ''}, found none")
            lo, hi = allp[:, :3].min(0), allp[:, :3].max(0)
            centre = (lo + hi) / 2
            z0 = float(np.median(allp[:, 2]))
            pose = np.array([[centre[0], centre[1], z0, 0.0, 0.0, 0.0]])
            t = np.array([0], np.int64)
            w.set_frames(t, pose)
            acc = ScanAccumulator(pose[0, :3])
            acc.add(0, allp[:, :3], robot_z=z0)
            w.add_lidar_scan(0, np.column_stack([allp[:, :3] - pose[0, :3], allp[:, 3]]).astype(np.float32))
            n_points = len(allp)
            kfs = np.array([0], np.int64)
        if progress is not None:
            progress("keyframe heightmaps", 0, len(kfs))  # the world DEMs are built first
        for k, sparse, gt in keyframe_maps(acc, t, pose, kfs, cfg, progress=(lambda n: progress("keyframe heightmaps", n, len(kfs))) if progress else None):
            w.add_keyframe(k, sparse, gt)
        w.manifest["source"] = {
            "importer": "clouds",
            "path": str(src),
            "poses": str(poses) if poses is not None else None,
            "pose_format": pose_fmt,
            "up": up,
            "sensor_axes": sensor_axes,
            "files": [fp.name for fp in paths],
            "georeference": georef,
            "frame": {"survey": "map (survey)" + (" of the georeferenced run: UTM moved into its map frame" if georef is not None else ""), "map": "map", "sensor": "sensor", "sensor origin": "sensor at the origin (one scan without poses)"}[mode],
            "extrinsics": extrinsics,
            "classes": classes,
            "map": {k: v for k, v in dataclasses.asdict(cfg).items() if k != "extra"},
            "counts": {"clouds": len(paths), "points": int(n_points), "keyframes": int(len(kfs)), **counts},
            "warnings": warnings,
        }
    return w.path
