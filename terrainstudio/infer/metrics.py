"""Evaluation in the form of doc 000 Table I.

Rows: RMS of the roll error [rad], pitch error [rad], z error [m] of the pose solved on a method's
map against the ground-truth pose, and the heightmap RMS [m] of the method's map against the
ground-truth map **on the cells whose ground-truth height is below 0.3 m** (doc 000 sec. IV-C: the
height of walls, trees ... is not well defined), both known. Two blocks as in the paper:
``measured`` (keyframes whose input map has no unknown cell) and ``all``.

Pooling: RMS over all evaluated frames (pose) and over all evaluated cells of all evaluated
keyframes (heightmap), i.e. ``sqrt(mean(err ** 2))`` of the pooled errors. Ground-truth pose in a
keyframe map's frame: ``z_gt = z_k - z_kf`` (the map's heights are relative to base_link at the
keyframe), roll and pitch unchanged.

Example:
    >>> import numpy as np
    >>> heightmap_errors(np.zeros((1, 2, 2)), np.array([[[0.1, 0.5], [np.nan, -0.2]]]))[0].tolist()
    [-0.1, 0.2]
"""

from __future__ import annotations

import numpy as np

__all__ = ["GT_HEIGHT_LIMIT", "rms", "heightmap_errors", "table_i", "pose_error_series"]

GT_HEIGHT_LIMIT = 0.3


def rms(err) -> float | None:
    """Root mean square of the finite values (None when there are none)."""
    e = np.asarray(err, float)
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e * e))) if e.size else None


def heightmap_errors(pred, gt, limit: float = GT_HEIGHT_LIMIT) -> tuple[np.ndarray, np.ndarray]:
    """Errors ``pred - gt`` on the cells with ``gt < limit`` where both are known.

    Args:
        pred, gt: ``(K, H, W)`` heights.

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


def _gt_pose_in_kf_frames(reader) -> tuple[np.ndarray, np.ndarray]:
    """``(gt (N, 3) [roll, pitch, z_rel], kf_of (N,))``.

    ``kf_of`` is the latest keyframe at or before each frame (frames before the first keyframe use
    keyframe 0). A session without keyframes (e.g. an import without point clouds) has no map to
    be relative to: ``kf_of`` is -1 and ``z_rel`` NaN for every frame.
    """
    poses = np.asarray(reader.poses, float).reshape(-1, 6)
    N = len(poses)
    kfi = np.asarray(reader.keyframe_indices, int).reshape(-1)
    if kfi.size == 0:
        return np.stack([poses[:, 3], poses[:, 4], np.full(N, np.nan)], -1), np.full(N, -1, int)
    kf_of = np.clip(np.searchsorted(kfi, np.arange(N), side="right") - 1, 0, len(kfi) - 1)
    z_rel = poses[:, 2] - poses[kfi[kf_of], 2]
    return np.stack([poses[:, 3], poses[:, 4], z_rel], -1), kf_of


def pose_error_series(reader, pose_result: dict) -> dict:
    """Per-frame errors (NaN where not computed): ``roll, pitch, z`` (prediction - ground truth)."""
    gt, _ = _gt_pose_in_kf_frames(reader)
    done = np.asarray(pose_result["done"], bool)
    out = {}
    for c, key in enumerate(("roll", "pitch", "z")):
        e = np.asarray(pose_result[key], float) - gt[:, c]
        out[key] = np.where(done, e, np.nan)
    return out


def _measured_keyframes(reader) -> np.ndarray:
    K = len(reader.keyframe_indices)
    return np.array([bool(np.isfinite(reader.input_heightmap(k).elevation).all()) for k in range(K)], bool)


def table_i(reader, map_results: dict, pose_results: dict, limit: float = GT_HEIGHT_LIMIT) -> dict:
    """The doc 000 Table I of one session.

    Args:
        reader: the session.
        map_results: ``{column: (maps (K, H, W), done (K,))}`` of map methods (e.g. ``"li"``).
        pose_results: ``{column: pose arrays}`` (``roll, pitch, z, done`` of length N) of the pose
            solved on each column's map (e.g. ``"li"``, ``"ground_truth"``).

    Returns:
        ``{"columns": [...], "blocks": {"measured" | "all": {"roll" | "pitch" | "z" |
        "heightmap": {column: value | None}}}, "counts": {...}, "gt_height_limit": limit}``.
    """
    columns = sorted(set(map_results) | set(pose_results), key=lambda c: (c != "li", c))
    gt_pose, kf_of = _gt_pose_in_kf_frames(reader)
    measured_kf = _measured_keyframes(reader)
    K = len(measured_kf)
    gt_maps = None
    blocks = {"measured": {}, "all": {}}
    counts = {"measured": {}, "all": {}}
    for block in blocks:
        kf_sel = measured_kf if block == "measured" else np.ones(K, bool)
        for row in ("roll", "pitch", "z", "heightmap"):
            blocks[block][row] = {}
        for col in columns:
            cnt = {}
            pr = pose_results.get(col)
            if pr is not None:
                in_block = kf_sel[kf_of] & (kf_of >= 0) if K else np.zeros(len(kf_of), bool)
                done_p = np.asarray(pr["done"], bool)
                if done_p.shape != kf_of.shape:
                    raise ValueError(f"pose_results[{col!r}]['done']: expected {kf_of.shape} (one per frame), found {done_p.shape}")
                sel = done_p & in_block
                for c, key in enumerate(("roll", "pitch", "z")):
                    blocks[block][key][col] = rms(np.asarray(pr[key], float)[sel] - gt_pose[sel, c])
                cnt["frames"] = int(sel.sum())
            else:
                for key in ("roll", "pitch", "z"):
                    blocks[block][key][col] = None
            mr = map_results.get(col)
            if mr is not None:
                maps, done = mr
                done = np.asarray(done, bool)
                if done.shape != kf_sel.shape:
                    raise ValueError(f"map_results[{col!r}] done: expected {kf_sel.shape} (one per keyframe), found {done.shape}")
                sel = done & kf_sel
                if sel.any():
                    if gt_maps is None:
                        gt_maps = np.stack([reader.ground_truth_heightmap(k).elevation for k in range(K)]).astype(np.float32)
                    errs, _ = heightmap_errors(maps[sel], gt_maps[sel], limit)
                    blocks[block]["heightmap"][col] = rms(errs)
                else:
                    blocks[block]["heightmap"][col] = None
                cnt["keyframes"] = int(sel.sum())
            elif col == "ground_truth":
                blocks[block]["heightmap"][col] = 0.0
            else:
                blocks[block]["heightmap"][col] = None
            counts[block][col] = cnt
    return {"columns": columns, "blocks": blocks, "counts": counts, "gt_height_limit": limit,
            "n_measured_keyframes": int(measured_kf.sum()), "n_keyframes": K}
