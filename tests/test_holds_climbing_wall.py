"""The holds pipeline on the simulator's ``climbing_wall`` run (true hold masks from the simulator)."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from terrainstudio.labels.holds import class_png_bytes
from terrainstudio.labels.patches_dataset import DatasetRequest, build_session_dataset
from terrainstudio.sessions import SessionReader

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def wall_run(tmp_path_factory):
    from terrainstudio.sessions.simulate.run import SimConfig, simulate
    from terrainstudio.sessions.simulate.sensors import LidarConfig

    out = tmp_path_factory.mktemp("cw")
    cfg = SimConfig(world="climbing_wall", duration_s=2.0, keyframe_interval_s=2.0, name="climbing_wall", features=False,
                    camera_rate_hz=1.0, world_truth_resolution=0.2, lidar=LidarConfig(beams=61, line_rate_hz=5.0),
                    map_shape=(64, 64))
    simulate(cfg, out)
    return out


def test_truth_dataset_and_painter_check(wall_run):
    r = SessionReader(wall_run / "climbing_wall")
    cam = r.cameras[0]
    truth = r.truth_holds(cam, 0)
    assert truth is not None and set(np.unique(truth)) <= {0, 1, 2, 3} and (truth > 0).any()
    ps = build_session_dataset(r, DatasetRequest(source="truth", camera=cam))
    base = ps.variant == 0
    assert len(ps) == 9 * int(base.sum()) and int(base.sum()) == 266 * len(r.camera_frames(cam))
    assert ps.labels[base].any()  # the simulator's holds give positive patches
    assert np.allclose(ps.tilt[base][:266], r.camera_tilt(cam)[0])
    # a perfect painter (the truth imported as a PNG) scores IoU 1 on every present class
    from terrainstudio.server import create_app

    c = TestClient(create_app(wall_run, start_viser=False))
    url = f"/api/sessions/climbing_wall/holds/{cam}/0"
    assert c.put(url + "/mask", params={"base_version": 0}, content=class_png_bytes(truth, color=True),
                 headers={"content-type": "image/png"}).status_code == 200
    iou = c.get(url + "/compare").json()["iou"]
    for k, cls in (("foot", 1), ("hand", 2), ("both", 3)):
        assert iou[k] == (1.0 if (truth == cls).any() else None)
    assert c.post(url + "/undo", json={"base_version": 1}).status_code == 200
    assert c.get(url + "/compare").json()["iou"]["any"] == 0.0
