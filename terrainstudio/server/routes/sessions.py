"""Session browser and replay data: list, details, per-frame data, signals, camera images, cells."""

from __future__ import annotations

import io
import sqlite3
from pathlib import Path

import numpy as np
from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import Response

from ..deps import State, check_frame

router = APIRouter(tags=["sessions"])


def _painted_images(db_path: Path | None, session_id: str) -> int:
    """How many images of the session have a painted hold mask (hold_masks of the label store)."""
    if db_path is None or not Path(db_path).is_file():
        return 0
    try:
        con = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=1.0)
        try:
            return int(con.execute("SELECT COUNT(*) FROM hold_masks WHERE session = ?", (session_id,)).fetchone()[0])
        finally:
            con.close()
    except sqlite3.Error:  # an older store without the holds table: none painted
        return 0


def _label_progress(db_path: Path | None, session_id: str, n_frames: int) -> float | None:
    """Fraction of frames covered by a terrain label (transitions table of the label store)."""
    if db_path is None or not Path(db_path).is_file() or n_frames <= 0:
        return None
    try:
        con = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=1.0)
        try:
            rows = con.execute(
                "SELECT frame, class_id FROM transitions WHERE session = ? ORDER BY frame", (session_id,)
            ).fetchall()
        finally:
            con.close()
    except sqlite3.Error:
        return None
    if not rows:
        return 0.0
    arr = np.asarray(rows, dtype=np.int64)
    starts = np.clip(arr[:, 0], 0, n_frames)
    ends = np.append(starts[1:], n_frames)
    labelled = ((ends - starts) * (arr[:, 1] > 0)).sum()
    return float(labelled) / n_frames


def session_summary(state, session_id: str, reader) -> dict:
    """The session browser's row of one session."""
    cams = list(reader.cameras or [])
    frames = {c: np.asarray(reader.camera_frames(c)) for c in cams}
    n_images = int(sum(len(f) for f in frames.values()))
    thumb = next(({"camera": c, "frame": int(f[len(f) // 2])} for c, f in frames.items() if len(f)), None)
    sensors = {
        "cameras": cams,
        "lidar_scans": int(len(reader.lidar_frames)) if reader.lidar_frames is not None else 0,
        "imu": reader.imu is not None,
        "odometry": reader.odometry is not None,
        "joints": list(reader.joint_names or []) if reader.joints is not None else [],
        "power": reader.power is not None,
        "velocity": reader.velocity is not None,
        "foot_force": reader.foot_force is not None,
    }
    return {
        "id": session_id,
        "name": reader.name,
        "robot": reader.robot_name,
        "duration_s": float(reader.duration_s),
        "n_frames": int(reader.n_frames),
        "n_keyframes": int(len(reader.keyframe_indices)),
        "sensors": sensors,
        "label_progress": _label_progress(state.workspace.db_path, session_id, int(reader.n_frames)),
        # images (every camera), how many carry painted holds (labelled work too), and the image the
        # browser shows as the run's thumbnail (the first camera's middle image)
        "n_images": n_images,
        "n_painted_images": _painted_images(state.workspace.db_path, session_id),
        "thumbnail": thumb,
    }


@router.get("/api/health")
def health(st: State) -> dict:
    """Version, data folder, routers, viser port."""
    from terrainstudio import __version__

    from . import ROUTER_NAMES

    return {
        "version": __version__,
        "data_dir": str(st.workspace.data_dir),
        "routers": list(ROUTER_NAMES),
        "viser_port": st.viz.port if st.viz is not None else None,
        "token_required": bool(st.token),
    }


@router.get("/api/sessions")
def list_sessions(st: State) -> dict:
    """Every valid session (browser rows) and every invalid one with its validation problems."""
    valid, invalid = st.sessions.scan()
    rows, bad = [], []
    for sid, _path in valid:
        try:
            row = dict(st.sessions.memo(sid, "summary", lambda sid=sid: session_summary(st, sid, st.sessions.get(sid))))
            # the label store changes without the folder: labels and painted images are read each time
            row["label_progress"] = _label_progress(st.workspace.db_path, sid, int(row["n_frames"]))
            row["n_painted_images"] = _painted_images(st.workspace.db_path, sid)
            rows.append(row)
        except Exception as exc:  # validated but failed to open: report, never crash
            bad.append({"id": sid, "problems": getattr(exc, "problems", []) or [{"message": str(exc)}]})
    for sid, _path, problems in invalid:
        bad.append({"id": sid, "problems": problems})
    return {"sessions": rows, "invalid": bad}


@router.get("/api/sessions/{session_id}")
def session_detail(session_id: str, st: State) -> dict:
    """Summary plus timestamps (ns), keyframe indices, cameras with intrinsics, and frame-rate."""
    sid = st.sessions.canonical_id(session_id)
    r = st.reader(session_id)
    out = session_summary(st, sid, r)
    ts = np.asarray(r.timestamps, np.int64)
    out["timestamps_ns"] = ts.tolist()
    out["t_s"] = ((ts - ts[0]) / 1e9).tolist() if len(ts) else []
    out["keyframe_indices"] = np.asarray(r.keyframe_indices).astype(int).tolist()
    out["cameras"] = []
    for name in r.cameras or []:
        c = r.camera(name)
        out["cameras"].append(
            {"name": name, "width": int(c.width), "height": int(c.height), "K": np.asarray(c.K).tolist(),
             "frames": np.asarray(r.camera_frames(name)).astype(int).tolist(), "has_depth": True}
        )
    out["manifest"] = r.manifest
    return out


def _speed(r) -> np.ndarray:
    if r.velocity is not None:
        v = np.asarray(r.velocity, float)
        return np.hypot(v[:, 0], v[:, 1])
    p = np.asarray(r.poses, float)
    t = np.asarray(r.timestamps, np.int64) / 1e9
    if len(t) < 2:
        return np.zeros(len(t))
    d = np.hypot(np.gradient(p[:, 0], t), np.gradient(p[:, 1], t))
    return d


def _list(a) -> list:
    a = np.asarray(a, float)
    return [None if not np.isfinite(x) else float(x) for x in a.ravel()]


@router.get("/api/sessions/{session_id}/signals")
def signals(session_id: str, st: State) -> dict:
    """Per-frame series for the plots: time (s), roll, pitch, yaw (rad), x, y, z (m), speed (m/s),
    power (W, null when not recorded), cot (doc 003 CoT per stride, null without power / velocity)."""
    r = st.reader(session_id)
    ts = np.asarray(r.timestamps, np.int64)
    p = np.asarray(r.poses, float)
    return {
        "t_s": _list((ts - ts[0]) / 1e9),
        "x": _list(p[:, 0]), "y": _list(p[:, 1]), "z": _list(p[:, 2]),
        "roll": _list(p[:, 3]), "pitch": _list(p[:, 4]), "yaw": _list(p[:, 5]),
        "speed": _list(_speed(r)),
        "power": _list(r.power) if r.power is not None else None,
        "cot": _cot_per_frame(r),
    }


def _cot_per_frame(r) -> list | None:
    """Doc 003's CoT per stride (docs/COT.md) held over each stride's frames; None without power / velocity."""
    from terrainstudio.learn.cot.signal import CotSignalError, cot_per_stride

    try:
        sig = cot_per_stride(r)
    except CotSignalError:
        return None
    out = np.full(int(r.n_frames), np.nan)
    out[sig.start[0]:sig.end[-1]] = np.repeat(sig.cot, sig.end - sig.start)  # strides are consecutive windows
    return _list(out)


@router.get("/api/sessions/{session_id}/frames/{frame}")
def frame_info(session_id: str, frame: int, st: State) -> dict:
    """One frame: time, ground-truth pose, odometry, the keyframe in force, camera images in force."""
    r = st.reader(session_id)
    k = check_frame(r, frame)
    ts = np.asarray(r.timestamps, np.int64)
    kf = int(r.keyframe_for_frame(k))  # -1: no keyframe at or before k (or none in the session)
    cams = {}
    for name in r.cameras or []:
        m = _camera_index(r, name, k)
        cams[name] = None if m is None else {"index": m, "frame": int(np.asarray(r.camera_frames(name))[m])}
    return {
        "frame": k,
        "t_ns": int(ts[k]),
        "t_s": float((ts[k] - ts[0]) / 1e9),
        "pose": _list(np.asarray(r.poses)[k]),
        "odometry": _list(np.asarray(r.odometry)[k]) if r.odometry is not None else None,
        "keyframe": kf if kf >= 0 else None,
        "keyframe_frame": int(np.asarray(r.keyframe_indices)[kf]) if kf >= 0 else None,
        "cameras": cams,
    }


def _camera_index(r, camera: str, frame: int) -> int | None:
    """Index of the latest image of ``camera`` at or before ``frame`` (None before the first)."""
    cf = np.asarray(r.camera_frames(camera)).astype(np.int64)
    m = int(np.searchsorted(cf, frame, side="right")) - 1
    return m if m >= 0 else None


def _png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def depth_scale_max(depth: np.ndarray) -> float:
    """The top of a depth image's colour scale (m): its 99th percentile of known depths."""
    d = np.asarray(depth, np.float32)
    finite = np.isfinite(d) & (d > 0)
    return max(float(np.percentile(d[finite], 99)) if finite.any() else 1.0, 1e-3)


def depth_to_rgb(depth: np.ndarray, d_max: float | None = None) -> np.ndarray:
    """Colourise a depth image ``(h, w)`` metres (NaN unknown) as ``(h, w, 3)`` uint8 (unknown black),
    turbo over ``[0, d_max]`` (default :func:`depth_scale_max`)."""
    from terrainstudio.viz.scene_colors import apply_colormap

    d = np.asarray(depth, np.float32)
    finite = np.isfinite(d) & (d > 0)
    hi = d_max if d_max is not None else depth_scale_max(d)
    rgb = apply_colormap(np.where(finite, d, np.nan), 0.0, max(hi, 1e-3), "turbo")
    return rgb


@router.get("/api/sessions/{session_id}/cameras/{camera}/frames/{frame}")
def camera_image(
    session_id: str,
    camera: str,
    frame: int,
    st: State,
    kind: str = Query("rgb", pattern="^(rgb|depth)$", description="rgb | depth (colourised)"),
):
    """PNG of the latest image of ``camera`` at or before ``frame``."""
    r = st.reader(session_id)
    k = check_frame(r, frame)
    if camera not in (r.cameras or []):
        raise HTTPException(404, f"camera: expected one of {list(r.cameras or [])}, found {camera!r}")
    m = _camera_index(r, camera, k)
    if m is None:
        raise HTTPException(404, f"camera {camera!r} has no image at or before frame {k}")
    headers = {"Cache-Control": "private, max-age=3600", "X-Image-Index": str(m)}
    if kind == "rgb":
        img = np.asarray(r.image(camera, m))
    else:
        d = r.depth(camera, m)
        if d is None:
            raise HTTPException(404, f"camera {camera!r} has no depth image {m}")
        hi = depth_scale_max(np.asarray(d))
        img = depth_to_rgb(np.asarray(d), hi)
        headers["X-Depth-Max-M"] = f"{hi:.4f}"  # the colour scale is turbo over [0, this] metres (the page's legend)
    return Response(_png(img), media_type="image/png", headers=headers)


@router.get("/api/sessions/{session_id}/cell")
def cell_values(
    session_id: str,
    st: State,
    frame: int = Query(..., description="frame index"),
    x: float = Query(..., description="world x (m)"),
    y: float = Query(..., description="world y (m)"),
) -> dict:
    """The map cell under world point (x, y) at ``frame``: its index and every layer's value
    (heights in world z) of every map shown for that frame (input, ground truth, support, predictions)."""
    r = st.reader(session_id)
    k = check_frame(r, frame)
    from terrainstudio.viz.scene_data import FrameMaps

    maps = FrameMaps.load(r, k, predictions=True)
    return maps.cell_report(float(x), float(y))
