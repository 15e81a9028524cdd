"""A recording of a real run: the Husky ROS 1 bag of ../shared/realdata, imported, logged in strict mode."""

from __future__ import annotations

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
pytestmark = pytest.mark.realdata


def test_husky_bag_recording_poses(realdata, tmp_path):
    from rerun.chunk import RrdReader

    from terrainstudio.sessions.importers.bag import import_bag
    from terrainstudio.sessions.reader import SessionReader
    from terrainstudio.viz.rerun_log import RerunLogConfig, log_session

    bag = realdata / "ros1_bag_husky" / "test1.bag"
    if not bag.is_file():
        pytest.skip("the Husky bag is absent")
    reader = SessionReader(import_bag(bag, tmp_path / "data"))
    rr.set_strict_mode(True)
    try:
        s = log_session(reader, tmp_path / "husky.rrd", RerunLogConfig(frames=(100, 600)))
    finally:
        rr.set_strict_mode(False)
    assert s.n_frames == 500
    poses = np.asarray(reader.poses)
    seen = []
    for chunk in RrdReader(tmp_path / "husky.rrd").stream():
        if chunk.entity_path == "/world/robot" and not chunk.is_static:
            rb = chunk.to_record_batch()
            t = rb.column("time").cast("int64").to_numpy()  # ns (real timestamps are not µs-aligned)
            for k, tr, tk in zip(rb.column("frame").to_pylist(), rb.column("Transform3D:translation").to_pylist(), t):
                seen.append(k)
                np.testing.assert_allclose(tr[0], poses[k, :3], atol=1e-4)
                assert tk == int(reader.timestamps[k]) - int(reader.timestamps[0])  # a duration since the first frame
    assert sorted(seen) == list(range(100, 600))
