"""Error metrics of doc 000 sec. IV (Tables I and II), shared by ``learn`` and ``infer``.

* :func:`heightmap_errors`: ``pred - reference`` on the cells whose reference height is known and
  below :data:`GT_HEIGHT_LIMIT` = 0.3 m (doc 000 sec. IV-C: the height of walls, trees ... is not
  well defined); :func:`rms` pools errors as ``sqrt(mean(err ** 2))``.
* :func:`poses_in_keyframe_frames`: every frame's pose in the frame of the keyframe map in force
  (the robot-centric, gravity- and yaw-aligned frame of base_link at the keyframe's *recorded*
  pose, where the maps are built): x, y rotated by ``-yaw_kf``, ``z - z_kf``, ``yaw - yaw_kf``,
  roll and pitch unchanged. ``truth=True`` takes the frame's true (noise-free) pose where the
  session has one (simulated runs).
* :func:`footprint_measured`: the **"measured"** rule of the Table I / II ``measured`` block
  (issue 13 item 6a). Doc 000 calls a heightmap fully measured when its input has no NaN; on our
  256 x 256 robot-centric maps that never happens (an input is 5-15 % known), so the rule is taken
  where it matters for the pose: a frame is *measured* when every mass point of the robot at the
  frame's ground-truth pose (with its joint angles) lies inside the map, in a cell whose input
  height is known. A keyframe is measured when it has at least one evaluated frame and all of them
  are measured (used for the heightmap row of the ``measured`` block).

Example:
    >>> import numpy as np
    >>> heightmap_errors(np.zeros((1, 2, 2)), np.array([[[0.1, 0.5], [np.nan, -0.2]]]))[0].tolist()
    [-0.1, 0.2]
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "GT_HEIGHT_LIMIT",
    "rms",
    "heightmap_errors",
    "poses_in_keyframe_frames",
    "gt_pose_in_kf_frames",
    "footprint_cells",
    "footprint_measured",
    "measured_frames",
    "measured_keyframes",
    "error_table",
    "POSE_ROWS",
    "TABLE_ROWS",
    "BLOCKS",
]

GT_HEIGHT_LIMIT = 0.3


def rms(err) -> float | None:
    """Root mean square of the finite values (None when there are none)."""
    e = np.asarray(err, float)
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e * e))) if e.size else None


def heightmap_errors(pred, gt, limit: float = GT_HEIGHT_LIMIT) -> tuple[np.ndarray, np.ndarray]:
    """Errors ``pred - gt`` on the cells with ``gt < limit`` where both are known.

    Args:
        pred, gt: ``(K, H, W)`` heights (``gt``: the reference, ground truth or true support).

    Returns:
        ``(errors (M,), per_map_rms (K,))`` (per-map RMS NaN where no cell qualifies).
    """
    pred = np.asarray(pred, float)
    gt = np.asarray(gt, float)
    if pred.shape != gt.shape:
        raise ValueError(f"pred: expected the ground-truth shape {gt.shape}, found {pred.shape}")
    with np.errstate(invalid="ignore"):
        m = np.isfinite(pred) & np.isfinite(gt) & (gt < limit)
    e = np.where(m, pred - gt, 0.0)
    n = m.reshape(len(m), -1).sum(1)
    per = np.sqrt((e * e).reshape(len(m), -1).sum(1) / np.maximum(n, 1))
    per = np.where(n > 0, per, np.nan)
    return (pred - gt)[m], per


def keyframe_of_frames(reader) -> np.ndarray:
    """``(N,)`` position of the latest keyframe at or before each frame (frames before the first
    keyframe use keyframe 0; -1 for every frame of a session without keyframes)."""
    N = len(reader.poses)
    kfi = np.asarray(reader.keyframe_indices, int).reshape(-1)
    if kfi.size == 0:
        return np.full(N, -1, int)
    return np.clip(np.searchsorted(kfi, np.arange(N), side="right") - 1, 0, len(kfi) - 1)


def poses_in_keyframe_frames(reader, truth: bool = False) -> tuple[np.ndarray, np.ndarray, str]:
    """``(rel (N, 6) [x, y, z, roll, pitch, yaw], kf_of (N,), source)``.

    ``rel`` is each frame's pose in its keyframe map's frame (see the module doc; for a session
    without keyframes NaN but for roll and pitch); ``source`` is ``"truth"`` when the true poses were used, else
    ``"recorded"``.
    """
    rec = np.asarray(reader.poses, float).reshape(-1, 6)
    tp = reader.truth_poses if truth else None
    src = "recorded" if tp is None else "truth"
    poses = rec if tp is None else np.asarray(tp, float).reshape(-1, 6)
    kf_of = keyframe_of_frames(reader)
    if len(kf_of) and kf_of[0] < 0:
        rel = np.full_like(poses, np.nan)
        rel[:, 3:5] = poses[:, 3:5]
        return rel, kf_of, src
    from terrainstudio.core.poses import relative_pose

    kfi = np.asarray(reader.keyframe_indices, int)
    rel = poses.copy()
    for k in np.unique(kf_of):
        sel = kf_of == k
        rel[sel] = relative_pose(poses[sel], rec[kfi[k]])
    return rel, kf_of, src


def gt_pose_in_kf_frames(reader, truth: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``(gt (N, 3) [roll, pitch, z_rel], kf_of (N,))`` (see :func:`poses_in_keyframe_frames`).

    A session without keyframes has no map to be relative to: ``kf_of`` is -1 and ``z_rel`` NaN
    for every frame (roll and pitch are still the frames' own).
    """
    rel, kf_of, _ = poses_in_keyframe_frames(reader, truth)
    return rel[:, [3, 4, 2]], kf_of


def footprint_cells(hm, poses, robot, joint_angles=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cells of ``hm`` under the robot's mass points at ``poses``.

    Args:
        hm: a :class:`~terrainstudio.core.Heightmap` (its geometry: shape, resolution, centre).
        poses: ``(F, 6)`` ``[x, y, z, roll, pitch, yaw]`` in the map's frame.
        robot: a :class:`~terrainstudio.robots.RobotModel`; joint_angles: ``None`` (default
            configuration), ``(J,)`` or ``(F, J)``.

    Returns:
        ``(i, j, inside)``, each ``(F, N)``: the cell containing each point and whether it lies in
        the map.
    """
    from terrainstudio.core.poses import pose_to_matrix

    T = pose_to_matrix(np.asarray(poses, float).reshape(-1, 6))
    P = robot.points_at(joint_angles)
    P = np.broadcast_to(P if P.ndim == 3 else P[None], (len(T), robot.n_points, 3))
    xy = np.einsum("fab,fnb->fna", T[:, :2, :3], P) + T[:, None, :2, 3]
    return hm.world_to_cell(xy)


def footprint_measured(hm, poses, robot, joint_angles=None, layer: str = "elevation") -> np.ndarray:
    """``(F,)`` bool: every mass point at each pose lies over a known cell of ``hm.layers[layer]``."""
    i, j, inside = footprint_cells(hm, poses, robot, joint_angles)
    known = np.isfinite(np.asarray(hm.layers[layer]))
    H, W = known.shape
    ok = inside & known[np.clip(i, 0, H - 1), np.clip(j, 0, W - 1)]
    return ok.all(1)


def measured_frames(reader, frames=None, truth: bool = False, robot=None) -> np.ndarray:
    """``(N,)`` bool: frames whose keyframe's input is known under the robot at the frame's
    ground-truth pose (:func:`footprint_measured`); False for frames not in ``frames`` (default:
    all) and for sessions without keyframes."""
    rel, kf_of, _ = poses_in_keyframe_frames(reader, truth)
    N = len(kf_of)
    out = np.zeros(N, bool)
    sel = np.zeros(N, bool)
    sel[np.arange(N) if frames is None else np.asarray(frames, int)] = True
    sel &= kf_of >= 0
    if not sel.any():
        return out
    robot = reader.robot() if robot is None else robot
    joints = reader.joints
    for k in np.unique(kf_of[sel]):
        f = np.nonzero(sel & (kf_of == k))[0]
        ja = None if joints is None else np.asarray(joints, float)[f]
        out[f] = footprint_measured(reader.input_heightmap(int(k)), rel[f], robot, ja)
    return out


def measured_keyframes(frame_measured, kf_of, frames, K: int) -> np.ndarray:
    """``(K,)`` bool: keyframes with at least one frame in ``frames`` and all of those measured."""
    fm = np.asarray(frame_measured, bool)
    f = np.asarray(frames, int)
    k = np.asarray(kf_of, int)[f]
    n = np.bincount(k[k >= 0], minlength=K)[:K]
    m = np.bincount(k[(k >= 0) & fm[f]], minlength=K)[:K]
    return (n > 0) & (m == n)


POSE_ROWS = ("roll", "pitch", "z")
TABLE_ROWS = POSE_ROWS + ("heightmap",)
BLOCKS = ("measured", "all")


def error_table(columns, pose_errors: dict, map_errors: dict) -> tuple[dict, dict]:
    """The ``measured`` / ``all`` blocks of a Table I / II from pooled errors.

    Args:
        columns: the column names, in order.
        pose_errors: ``{column: {"err": (F, 3) [roll, pitch, z] errors, "measured": (F,) bool}}``
            over the evaluated frames.
        map_errors: ``{column: {"err": [errors (M_k,) per evaluated keyframe], "measured": (K',)
            bool}}`` (heightmap errors from :func:`heightmap_errors`).

    Returns:
        ``(blocks, counts)``: ``blocks[block][row][column]`` RMS (rad / m; None where nothing was
        evaluated) and ``counts[block][column]`` ``{"frames", "keyframes"}`` (the keys whose input
        is given).
    """
    blocks = {b: {row: {} for row in TABLE_ROWS} for b in BLOCKS}
    counts = {b: {} for b in BLOCKS}
    for b in BLOCKS:
        for col in columns:
            cnt = {}
            pe = pose_errors.get(col)
            err = np.zeros((0, 3)) if pe is None else np.asarray(pe["err"], float).reshape(-1, 3)
            sel = np.ones(len(err), bool) if b == "all" or pe is None else np.asarray(pe["measured"], bool)
            for c, key in enumerate(POSE_ROWS):
                blocks[b][key][col] = rms(err[sel, c])
            if pe is not None:
                cnt["frames"] = int(sel.sum())
            me = map_errors.get(col)
            blocks[b]["heightmap"][col] = None
            if me is not None:
                ksel = np.ones(len(me["err"]), bool) if b == "all" else np.asarray(me["measured"], bool)
                picked = [e for e, s in zip(me["err"], ksel) if s]
                blocks[b]["heightmap"][col] = rms(np.concatenate(picked)) if picked else None
                cnt["keyframes"] = int(ksel.sum())
            counts[b][col] = cnt
    return blocks, counts
