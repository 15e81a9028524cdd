"""The striped test world of :mod:`terrainstudio.testing.striped`: its analytic renderer is consistent."""

from __future__ import annotations

import numpy as np

from terrainstudio.testing.striped import camera_T, class_at_x, render


def test_render_truth_is_consistent():
    """The analytic renderer: depth is the optical-axis distance to the plane, truth = stripe class."""
    K = np.array([[120.0, 0, 79.5], [0, 120.0, 59.5], [0, 0, 1]])
    pose = np.array([3.5, 0.0, 0.5, 0.0, 0.0, 0.0])
    rgb, depth, cls = render(pose, K, camera_T(), 160, 120)
    # bottom centre pixel: back-project with its depth and check it lies on z = 0 with that class
    from terrainstudio.labels.propagate import pose_matrices

    v, u = 119, 80
    p_cam = np.linalg.inv(K) @ np.array([u, v, 1.0]) * depth[v, u]
    p_w = (pose_matrices(pose[None])[0] @ camera_T() @ np.append(p_cam, 1))[:3]
    assert abs(p_w[2]) < 1e-5  # depth is float32
    assert cls[v, u] == class_at_x(p_w[0])
    assert len(np.unique(cls)) >= 2  # a stripe border is in view
