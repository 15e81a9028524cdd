"""Evaluation in the form of doc 000 Table I.

Rows: RMS of the roll error [rad], pitch error [rad], z error [m] of the pose solved on a method's
map against the ground-truth pose, and the heightmap RMS [m] of the method's map against the
ground-truth map **on the cells whose ground-truth height is below 0.3 m** (doc 000 sec. IV-C: the
height of walls, trees ... is not well defined), both known. Two blocks as in the paper:
``measured`` and ``all``. A frame is *measured* when the input map of its keyframe is known under
every mass point of the robot at the frame's ground-truth pose; a keyframe when all its frames
are (:func:`terrainstudio.learn.metrics.footprint_measured`, docs/LEARN.md).

Pooling: RMS over all evaluated frames (pose) and over all evaluated cells of all evaluated
keyframes (heightmap), i.e. ``sqrt(mean(err ** 2))`` of the pooled errors. Ground-truth pose in a
keyframe map's frame: ``z_gt = z_k - z_kf`` (the map's heights are relative to base_link at the
keyframe), roll and pitch unchanged. The metric code itself lives in
:mod:`terrainstudio.learn.metrics` (shared with ``terrainstudio evaluate support``).

Example:
    >>> import numpy as np
    >>> heightmap_errors(np.zeros((1, 2, 2)), np.array([[[0.1, 0.5], [np.nan, -0.2]]]))[0].tolist()
    [-0.1, 0.2]
"""

from __future__ import annotations

import numpy as np

from terrainstudio.learn.metrics import (
    GT_HEIGHT_LIMIT,
    error_table,
    gt_pose_in_kf_frames,
    heightmap_errors,
    measured_frames,
    measured_keyframes,
    rms,
)

__all__ = ["GT_HEIGHT_LIMIT", "rms", "heightmap_errors", "table_i", "pose_error_series"]

_gt_pose_in_kf_frames = gt_pose_in_kf_frames  # the name this module used before


def pose_error_series(reader, pose_result: dict) -> dict:
    """Per-frame errors (NaN where not computed): ``roll, pitch, z`` (prediction - ground truth)."""
    gt, _ = gt_pose_in_kf_frames(reader)
    done = np.asarray(pose_result["done"], bool)
    out = {}
    for c, key in enumerate(("roll", "pitch", "z")):
        e = np.asarray(pose_result[key], float) - gt[:, c]
        out[key] = np.where(done, e, np.nan)
    return out


def table_i(reader, map_results: dict, pose_results: dict, limit: float = GT_HEIGHT_LIMIT) -> dict:
    """The doc 000 Table I of one session.

    Args:
        reader: the session.
        map_results: ``{column: (maps (K, H, W), done (K,))}`` of map methods (e.g. ``"li"``).
        pose_results: ``{column: pose arrays}`` (``roll, pitch, z, done`` of length N) of the pose
            solved on each column's map (e.g. ``"li"``, ``"ground_truth"``).

    Returns:
        ``{"columns": [...], "blocks": {"measured" | "all": {"roll" | "pitch" | "z" |
        "heightmap": {column: value | None}}}, "counts": {...}, "gt_height_limit": limit,
        "heightmap_reference": "ground_truth" | "truth_support" (flexible runs: Table II),
        "n_measured_keyframes", "n_keyframes", "n_measured_frames", "n_frames"}``.
    """
    columns = sorted(set(map_results) | set(pose_results), key=lambda c: (c != "li", c))
    gt_pose, kf_of = gt_pose_in_kf_frames(reader)
    N = len(kf_of)
    K = len(reader.keyframe_indices)
    frame_meas = measured_frames(reader)
    kf_meas = measured_keyframes(frame_meas, kf_of, np.arange(N), K)
    pose_errors = {}
    for col, pr in pose_results.items():
        done_p = np.asarray(pr["done"], bool)
        if done_p.shape != kf_of.shape:
            raise ValueError(f"pose_results[{col!r}]['done']: expected {kf_of.shape} (one per frame), found {done_p.shape}")
        sel = done_p & (kf_of >= 0)
        err = np.stack([np.asarray(pr[key], float)[sel] - gt_pose[sel, c] for c, key in enumerate(("roll", "pitch", "z"))], -1)
        pose_errors[col] = {"err": err, "measured": frame_meas[sel]}
    map_errors = {}
    gt_maps = None
    # rigid runs: heightmaps against the dense ground truth (Table I); flexible runs (vegetation
    # above the support, the rule of learn.support.evaluate.terrain_kind): against the true support
    # layer (Table II), as `terrainstudio evaluate support` does
    reference = "ground_truth"
    if K and map_results:
        from terrainstudio.learn.support.evaluate import terrain_kind

        if terrain_kind(reader, np.arange(K))[0] == "flexible":
            reference = "truth_support"
    for col, (maps, done) in map_results.items():
        done = np.asarray(done, bool)
        if done.shape != (K,):
            raise ValueError(f"map_results[{col!r}] done: expected {(K,)} (one per keyframe), found {done.shape}")
        sel = np.nonzero(done)[0]
        if len(sel) and gt_maps is None:
            ref = reader.truth_support_heightmap if reference == "truth_support" else reader.ground_truth_heightmap
            gt_maps = np.stack([ref(k).elevation for k in range(K)]).astype(np.float32)
        errs = [heightmap_errors(maps[k : k + 1], gt_maps[k : k + 1], limit)[0] for k in sel]
        map_errors[col] = {"err": errs, "measured": kf_meas[sel]}
    blocks, counts = error_table(columns, pose_errors, map_errors)
    if "ground_truth" in columns and "ground_truth" not in map_errors and reference == "ground_truth":
        for block in blocks.values():
            block["heightmap"]["ground_truth"] = 0.0
    return {"columns": columns, "blocks": blocks, "counts": counts, "gt_height_limit": limit, "heightmap_reference": reference,
            "n_measured_keyframes": int(kf_meas.sum()), "n_keyframes": K,
            "n_measured_frames": int(frame_meas.sum()), "n_frames": int(N)}
