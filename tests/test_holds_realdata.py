"""Doc 004 patches on real Kinect RGB-D frames (../shared/realdata/rgbd_kinect; skipped when absent)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from terrainstudio.labels.patches import build_image_patches, propose_regions


@pytest.mark.realdata
@pytest.mark.parametrize("k", [1, 2, 3])
def test_proposal_and_patches_on_real_kinect_frame(realdata, k):
    root = realdata / "rgbd_kinect"
    bgr = cv2.imread(str(root / "color" / f"{k}.png"), cv2.IMREAD_COLOR)
    raw = cv2.imread(str(root / "depth" / f"{k}.pgm"), cv2.IMREAD_UNCHANGED)
    if bgr is None or raw is None:
        pytest.skip(f"frame {k} not readable")
    depth = raw.astype(np.float32) / 1000.0
    depth[raw == 0] = np.nan
    assert depth.shape == (480, 640)
    prop = propose_regions(depth)
    # independent reference: nanmean of each 50 x 50 window by slicing
    for i in range(0, len(prop), 11):
        x, y = prop.centers[i]
        win = depth[max(0, y - 25):y + 25, max(0, x - 25):x + 25]
        if np.isfinite(win).any():
            d = float(np.nanmean(win))
            assert prop.depth[i] == pytest.approx(d, rel=1e-5)
            assert prop.size[i] == int(np.floor(10 * 8.0 / d + 0.5))
        else:
            assert not prop.depth_valid[i]
    assert prop.depth_valid.mean() > 0.5
    ps = build_image_patches(bgr[..., ::-1].copy(), depth, np.zeros((480, 640), np.uint8), tilt=-0.3)
    assert len(ps) == 2394 and np.isfinite(ps.images).all()
    assert ps.images[:, 0].min() >= -1 and ps.images[:, 0].max() <= 1
    assert not ps.labels.any()
