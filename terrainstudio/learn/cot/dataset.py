"""Where the features come from (doc 003 sec. III-C): the robot's RGB-D view and the aerial scan.

* **Learning phase** (:func:`robot_view_features`): each RGB-D image of the run is back-projected
  (``p = T_map_base(k) T_base_camera d K^-1 [u, v, 1]``, with the recorded pose of its frame)
  into a georeferenced coloured cloud; ``n_queries`` of its points between ``min_range`` and
  ``max_range`` ahead of the camera are described with that cloud (the robot's own view) and go
  to the feature store with the image's time.
* **Inference phase** (:func:`aerial_features_at`): the aerial scan's points near the path are
  described with the whole aerial cloud.

Both use the same **global ground plane**, the map frame's horizontal plane (``z = 0``, normal
``e_z``; the simulator's and a georeferenced survey's map frame is gravity-aligned), so that a
height means the same in both views.
"""

from __future__ import annotations

import numpy as np

from .features import FeatureConfig, compute_features

__all__ = ["MAP_PLANE", "robot_view_features", "aerial_features_at", "camera_cloud"]

MAP_PLANE = (np.zeros(3), np.array([0.0, 0.0, 1.0]))


def camera_cloud(reader, cam: str, m: int, pixel_step: int = 2):
    """Image ``m`` of camera ``cam`` as a map-frame cloud: ``(xyz (P, 3), rgb (P, 3) 0..1, range (P,))``."""
    from terrainstudio.core import pose_to_matrix

    info = reader.camera(cam)
    depth = reader.depth(cam, m)
    if depth is None:
        raise ValueError(f"session {reader.name}: camera {cam!r} has no depth; doc 003's robot view needs RGB-D images")
    rgb = reader.image(cam, m)
    k = int(reader.camera_frames(cam)[m])
    d = depth[::pixel_step, ::pixel_step]
    c = rgb[::pixel_step, ::pixel_step]
    h, w = depth.shape
    vv, uu = np.mgrid[0:h:pixel_step, 0:w:pixel_step]
    ok = np.isfinite(d) & (d > 0)
    K = info.K
    z = d[ok].astype(np.float64)
    pc = np.column_stack([(uu[ok] - K[0, 2]) / K[0, 0] * z, (vv[ok] - K[1, 2]) / K[1, 1] * z, z])
    T = pose_to_matrix(reader.poses[k]) @ reader.camera_pose(cam, m)
    pw = pc @ T[:3, :3].T + T[:3, 3]
    return pw, c[ok].astype(np.float64) / 255.0, np.linalg.norm(pc, axis=1)


def robot_view_features(reader, n_queries: int = 150, min_range: float = 0.5, max_range: float = 3.0, pixel_step: int = 2,
                        min_points: int = 5, seed: int = 0, cfg: FeatureConfig | None = None):
    """Features the robot extracts from its own RGB-D view, image by image.

    Yields:
        ``(t_ns, xyz (M, 3), features (M, 23))`` per image (points with fewer than ``min_points``
        neighbours within ``r_geom`` are left out).
    """
    rng = np.random.default_rng([seed, 3003])
    t_all = np.asarray(reader.timestamps, np.int64)
    for cam in reader.cameras:
        frames = reader.camera_frames(cam)
        for m in range(len(frames)):
            P, C, rng_m = camera_cloud(reader, cam, m, pixel_step)
            cand = np.flatnonzero((rng_m >= min_range) & (rng_m <= max_range))
            if len(cand) == 0:
                continue
            q = rng.choice(cand, size=min(n_queries, len(cand)), replace=False)
            F, cnt = compute_features(P, C, queries=P[q], cfg=cfg, plane=MAP_PLANE)
            keep = cnt >= min_points
            yield int(t_all[frames[m]]), P[q][keep], F[keep]


def aerial_features_at(xyz, rgb, positions_xy, radius: float = 0.2, cfg: FeatureConfig | None = None, tree=None):
    """Features of the aerial points within ``radius`` (horizontal) of any of ``positions_xy (S, 2)``.

    Returns:
        ``(xyz (M, 3), features (M, 23), counts (M,))`` of those points, described with the whole scan.
    """
    from scipy.spatial import cKDTree

    cfg = cfg or FeatureConfig()
    tree = tree or cKDTree(np.asarray(xyz)[:, :2])
    near = tree.query_ball_point(np.asarray(positions_xy, np.float64), radius, return_sorted=False)
    idx = np.unique(np.concatenate([np.asarray(n, np.int64) for n in near] + [np.zeros(0, np.int64)]))
    if len(idx) == 0:
        return np.zeros((0, 3)), np.zeros((0, 23)), np.zeros(0, np.int64)
    # describe them with the scan around the path only (every neighbour within r_geom is kept)
    lo = np.asarray(positions_xy).min(0) - radius - cfg.r_geom - 0.01
    hi = np.asarray(positions_xy).max(0) + radius + cfg.r_geom + 0.01
    box = np.flatnonzero(((xyz[:, :2] >= lo) & (xyz[:, :2] <= hi)).all(1))
    F, cnt = compute_features(xyz[box], rgb[box], queries=xyz[idx], cfg=cfg, plane=MAP_PLANE)
    return xyz[idx], F, cnt
