"""The physics baselines of doc 000 as registered inference methods.

* ``li`` (map): doc 000's "li" -- unknown cells of the sparse input map filled by linear
  interpolation (:func:`terrainstudio.core.gapfill.fill_linear`).
* ``pose`` (pose): the first-principle pose (doc 000 eq. 1 with the collision constraints) solved
  on a map by :func:`terrainstudio.physics.solve_pose`; parameter ``map`` picks the map:
  ``"li"`` (default: the li baseline, doc 000 Table I column "li"), ``"ground_truth"``,
  ``"input"`` or ``"truth_support"``. Each frame's pose is solved on the map of the keyframe in
  force, in that map's frame: x, y, yaw are the frame's ground-truth values relative to the
  keyframe pose, the solver returns z, roll, pitch. Any other map method (a learned model of
  ``models/``) is a valid ``map`` too: its cached maps are read, computed first when missing.
"""

from __future__ import annotations

import numpy as np

from ..registry import InferenceMethod, RunContext, register_method

__all__ = ["LI", "POSE", "SESSION_MAPS", "pose_map_sources", "map_stack_for_keyframes"]

SESSION_MAPS = ("ground_truth", "input", "truth_support")  # maps the session itself holds


def pose_map_sources() -> tuple[str, ...]:
    """Every valid ``map`` of the pose method: the session's maps and every registered map method."""
    from ..registry import list_methods

    return SESSION_MAPS + tuple(m.name for m in list_methods() if m.kind == "map")


def _map_method(source: str):
    from ..registry import list_methods

    return next((m for m in list_methods() if m.kind == "map" and m.name == source), None)


def _run_li(ctx: RunContext) -> np.ndarray:
    from terrainstudio.core.gapfill import fill_linear

    out = []
    total = len(ctx.indices)
    for n, kf in enumerate(ctx.indices):
        ctx.check_cancelled()
        h = np.asarray(ctx.reader.input_heightmap(int(kf)).elevation, np.float32)
        out.append(fill_linear(h, ctx.params.get("max_hole_cells")).astype(np.float32))
        ctx.progress(n + 1, total, f"li: keyframe {int(kf)}")
    return np.stack(out) if out else np.zeros((0, 0, 0), np.float32)


LI = register_method(
    InferenceMethod(
        name="li",
        version="1",
        kind="map",
        title="fill gaps (li): linear interpolation of the sparse input map (doc 000 baseline)",
        params={"max_hole_cells": None},
        run_keyframes=_run_li,
    ),
    replace=True,
)


def map_stack_for_keyframes(reader, source: str, kfs: np.ndarray, cache=None) -> np.ndarray:
    """``(len(kfs), H, W)`` float32 maps of ``source`` for keyframes ``kfs``.

    ``"li"`` reads the li cache (default parameters) and raises ``LookupError`` for keyframes not
    computed yet; the other sources are read from the session.
    """
    kfs = np.asarray(kfs, int)
    m = _map_method(source) if source not in SESSION_MAPS else None
    if m is not None:
        got = cache.load_maps(m, m.resolve_params(None)) if cache is not None else None
        if got is None or not got[1][kfs].all():
            missing = kfs if got is None else kfs[~got[1][kfs]]
            raise LookupError(f"{source} maps of keyframes {missing.tolist()} are not computed")
        return got[0][kfs]
    if source == "ground_truth":
        return np.stack([reader.ground_truth_heightmap(int(k)).elevation for k in kfs]).astype(np.float32)
    if source == "input":
        return np.stack([reader.input_heightmap(int(k)).elevation for k in kfs]).astype(np.float32)
    if source == "truth_support":
        maps = [reader.truth_support_heightmap(int(k)) for k in kfs]
        if any(m is None for m in maps):
            raise ValueError("map: 'truth_support' is not recorded in this session (simulated runs only)")
        return np.stack([m.elevation for m in maps]).astype(np.float32)
    raise ValueError(f"map: expected one of {list(pose_map_sources())}, found {source!r}")


def _robot_joints(r, robot) -> np.ndarray | None:
    """The recorded joint angles ``(N, J)`` of the robot's joints, by name (a wheeled robot without
    joints takes none of a recording's wheel / flipper joint states); an error names the joints the
    robot needs and the recording lacks."""
    if r.joints is None or not robot.joint_names:
        return None
    names = list(r.joint_names or [])
    missing = [n for n in robot.joint_names if n not in names]
    if missing:
        raise ValueError(f"joints: expected recorded angles of the robot {r.robot_name!r}'s joints {robot.joint_names}, found joints {names} (missing {missing}); import the session with the right --robot")
    return np.asarray(r.joints, float)[:, [names.index(n) for n in robot.joint_names]]


def _run_pose(ctx: RunContext) -> dict:
    from terrainstudio.physics import solve_pose
    from terrainstudio.core import relative_pose

    r = ctx.reader
    source = ctx.params["map"]
    if source not in pose_map_sources():
        raise ValueError(f"map: expected one of {list(pose_map_sources())}, found {source!r}")
    robot = r.robot()
    frames = np.asarray(ctx.indices, int)
    poses = np.asarray(r.poses, float)
    kf_idx = np.asarray(r.keyframe_indices, int)
    kf_of = np.array([int(r.keyframe_for_frame(int(k))) for k in frames], int)
    joints = _robot_joints(r, robot)
    M = len(frames)
    out = {k: np.full(M, np.nan) for k in ("roll", "pitch", "z", "z_world", "max_violation")}
    out["converged"] = np.zeros(M, bool)
    chunk = 64
    done = 0
    for kf in np.unique(kf_of):
        ctx.check_cancelled()
        sel = np.nonzero(kf_of == kf)[0]
        hm0 = r.input_heightmap(int(kf))
        heights = map_stack_for_keyframes(r, source, np.array([kf]), ctx.cache)[0]
        ref = poses[kf_idx[kf]]
        rel = relative_pose(poses[frames[sel]], ref)
        for s in range(0, len(sel), chunk):
            ctx.check_cancelled()
            part = sel[s : s + chunk]
            rp = rel[s : s + chunk]
            B = len(part)
            sol = solve_pose(
                heights[None],
                rp[:, 0], rp[:, 1], rp[:, 5], robot,
                joint_angles=None if joints is None else joints[frames[part]],
                resolution=hm0.resolution, center=hm0.center, tol=float(ctx.params["tol"]),
            )
            out["roll"][part] = np.asarray(sol.roll, float)
            out["pitch"][part] = np.asarray(sol.pitch, float)
            out["z"][part] = np.asarray(sol.z, float)
            out["z_world"][part] = np.asarray(sol.z, float) + ref[2]
            out["max_violation"][part] = np.asarray(sol.max_violation, float)
            out["converged"][part] = np.asarray(sol.converged, bool)
            done += B
            ctx.progress(done, M, f"pose on {source}: keyframe {int(kf)}")
    return out


POSE = register_method(
    InferenceMethod(
        name="pose",
        version="2",  # 2: converged = feasible and the KKT balance holds (solver stationarity)
        kind="pose",
        title="solve the pose on this map (first-principle model, doc 000 eq. 1)",
        params={"map": "li", "tol": 1e-3},
        run_frames=_run_pose,
        depends_on=lambda p: [p["map"]] if p.get("map") not in SESSION_MAPS and _map_method(p.get("map")) is not None else [],
    ),
    replace=True,
)
