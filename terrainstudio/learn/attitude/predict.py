"""Attitude prediction on a whole run and the flipper-mode advisor (doc 002 sec. 4.2, conclusion).

* :func:`predict_run`: for every frame ``i`` where the robot moves and the ROI ``D`` ahead has at
  most T = 2 unknown cells, the roll and pitch each method predicts for the moment the robot has
  travelled ``D`` further (its arrival frame ``j`` by travelled distance, -1 past the run's end);
* :func:`danger_intervals`: frame ranges where a predicted attitude passes the overturning limits
  (doc 002 ch. 7: pitch 45 deg, roll 35 deg; configurable);
* :func:`advise_modes`: for the DEM ``D`` ahead of one frame, the attitude predicted in each of the
  five flipper modes of Table 2.1 (every method, and the pose solver on the same DEM) and the
  safest mode: the one with the smallest ``max(|pitch| / pitch_limit, |roll| / roll_limit)`` by
  the advising method (the GP when the model has one).
"""

from __future__ import annotations

import numpy as np

from .dataset import (
    AttitudeSamples,
    _mode_numbers,
    attitude_samples,
    check_attitude_robot,
    dem_from_moments,
    mode_flippers,
    roi_moments,
    world_voxels,
)

__all__ = ["predict_run", "danger_intervals", "advise_modes", "DEFAULT_LIMITS_DEG"]

DEFAULT_LIMITS_DEG = {"pitch": 45.0, "roll": 35.0}


def predict_run(model, reader, shift_dm: int, vox=None, progress=None, check_cancelled=None, chunk: int = 500) -> dict:
    """Predictions ``D = shift_dm`` decimetres ahead for the frames of a run.

    Args:
        progress: ``progress(stage, done, total)`` after the voxels, the ROIs and each chunk of
            ``chunk`` predicted frames (the ``predict_attitude`` job's progress).
        check_cancelled: called between those steps; raises to stop (the job's cancel).

    Returns:
        ``{"frame": (M,), "arrival_frame": (M,) (-1: past the end), "mode": (M,),
        "predicted": {method: {"roll", "pitch"[, "roll_std", "pitch_std"]}}}`` (rad).
    """
    report = progress or (lambda stage, done, total: None)
    stop = check_cancelled or (lambda: None)
    if vox is None:
        report("voxels", 0, 1)
        vox = world_voxels(reader, model.data_config)
        stop()
    report("regions of interest", 0, 1)
    s = attitude_samples(reader, int(shift_dm), model.data_config, vox, require_future=False)
    stop()
    M = len(s)
    parts = []
    for a in range(0, M, chunk):
        report("predict", a, M)
        parts.append(model.predict_samples(s.take(np.arange(a, min(a + chunk, M))), with_std=True))
        stop()
    report("predict", M, M)
    if parts:
        pred = {m: {k: np.concatenate([p[m][k] for p in parts]) for k in parts[0][m]} for m in parts[0]}
    else:
        pred = {m: {"roll": np.zeros(0), "pitch": np.zeros(0)} for m in model.methods}
    return {"frame": s.frame, "arrival_frame": s.target_frame, "mode": s.mode, "predicted": pred}


def danger_intervals(frames: np.ndarray, roll: np.ndarray, pitch: np.ndarray, limits_deg=None, n_frames: int | None = None) -> list[list[int]]:
    """``[[first, last], ...]`` (inclusive frame ranges) where ``|pitch|`` or ``|roll|`` passes its limit.

    Consecutive flagged frames (gaps of one frame allowed) form one interval.
    """
    lim = {**DEFAULT_LIMITS_DEG, **(limits_deg or {})}
    f = np.asarray(frames, np.int64)
    bad = (np.abs(np.degrees(pitch)) > lim["pitch"]) | (np.abs(np.degrees(roll)) > lim["roll"])
    fb = f[bad]
    if not len(fb):
        return []
    cut = np.flatnonzero(np.diff(fb) > 2) + 1
    starts = np.concatenate([[0], cut])
    ends = np.concatenate([cut, [len(fb)]]) - 1
    return [[int(fb[a]), int(fb[b])] for a, b in zip(starts, ends)]


def advise_modes(model, reader, frame: int, shift_dm: int, vox=None, limits_deg=None, physics: bool = True) -> dict:
    """The attitude ``D`` ahead of ``frame`` in each of the five flipper modes, the safest marked.

    Returns:
        ``{"frame", "distance_cm", "unknown_cells", "method", "modes": [{"mode", "name", "front_deg",
        "hind_deg", "predicted": {method: {"roll_deg", "pitch_deg"}}, "physics": {...} | None,
        "risk"}], "safest": mode number, "current_mode"}``. ``risk`` is
        ``max(|pitch| / pitch_limit, |roll| / roll_limit)`` of the advising method (>= 1: overturning).
    """
    check_attitude_robot(reader)
    n = reader.n_frames
    if not 0 <= int(frame) < n:
        raise ValueError(f"frame: expected 0..{n - 1}, found {frame}")
    cfg = model.data_config
    lim = {**DEFAULT_LIMITS_DEG, **(limits_deg or {})}
    vox = vox if vox is not None else world_voxels(reader, cfg)
    poses = np.asarray(reader.poses, np.float64)
    robot = reader.robot()
    numbers = sorted(robot.mode_numbers)
    fr = np.full(len(numbers), int(frame))
    cnt, mean, var = roi_moments(vox, poses, fr[:1], [shift_dm], cfg)
    elev, v, unknown = dem_from_moments(cnt, mean, var, cfg.fill_radius)
    fl = mode_flippers(robot, numbers)
    pred = model.predict_rois(np.repeat(elev, len(numbers), 0), np.repeat(v, len(numbers), 0), fl)
    method = "gp" if "gp" in pred else model.methods[0]
    phys = None
    if physics:
        from .evaluate import physics_attitude

        s = AttitudeSamples(elev.repeat(len(numbers), 0).astype(np.float32), v.repeat(len(numbers), 0).astype(np.float32), fr, fr,
                            np.zeros(len(numbers)), np.zeros(len(numbers)), np.asarray(numbers), fl, np.repeat(unknown, len(numbers)), int(shift_dm))
        phys = physics_attitude(reader, vox, s, cfg)
    rows = []
    for k, m in enumerate(numbers):
        p = {meth: {"roll_deg": float(np.degrees(pred[meth]["roll"][k])), "pitch_deg": float(np.degrees(pred[meth]["pitch"][k]))} for meth in pred}
        risk = max(abs(p[method]["pitch_deg"]) / lim["pitch"], abs(p[method]["roll_deg"]) / lim["roll"])
        ph = None
        if phys is not None and np.isfinite(phys[0][k]):
            ph = {"roll_deg": float(np.degrees(phys[0][k])), "pitch_deg": float(np.degrees(phys[1][k]))}
        rows.append({"mode": int(m), "name": robot.mode_numbers[m], "front_deg": float(np.degrees(fl[k, 0])),
                     "hind_deg": float(np.degrees(fl[k, 1])), "predicted": p, "physics": ph, "risk": float(risk)})
    safest = min(rows, key=lambda r: r["risk"])["mode"]
    return {"frame": int(frame), "distance_cm": int(shift_dm) * 10, "unknown_cells": int(unknown[0]),
            "reliable": bool(unknown[0] <= cfg.max_unknown), "method": method, "limits_deg": lim, "modes": rows,
            "safest": int(safest), "current_mode": int(_mode_numbers(reader)[int(frame)])}
