"""Issue 19 point 11 (recording items): two recordings of one session have recording ids of their
own (they do not merge in the viewer), and the ``time`` timeline is a duration since the first
frame (a run starting at t = 0 showed 1970 dates)."""

from __future__ import annotations

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from terrainstudio.sessions import SessionReader  # noqa: E402
from terrainstudio.testing.rerun_testdata import write_rerun_test_session  # noqa: E402
from terrainstudio.viz.rerun_log import RerunLogConfig, log_session  # noqa: E402


def test_recordings_have_their_own_ids_and_a_duration_timeline(tmp_path):
    s = write_rerun_test_session(tmp_path, n_frames=20)
    cfg = RerunLogConfig(max_meshes=1, depth="none")
    log_session(s, tmp_path / "a.rrd", cfg)
    log_session(s, tmp_path / "b.rrd", cfg)
    ids = [RrdReader(tmp_path / n).recordings()[0].recording_id for n in ("a.rrd", "b.rrd")]
    assert ids[0] != ids[1] and all(i.startswith("rerun_test") for i in ids)
    # an explicit id is kept
    log_session(s, tmp_path / "c.rrd", RerunLogConfig(max_meshes=1, depth="none", recording_id="mine"))
    assert RrdReader(tmp_path / "c.rrd").recordings()[0].recording_id == "mine"
    ts = np.asarray(SessionReader(s).timestamps)
    for chunk in RrdReader(tmp_path / "a.rrd").stream():
        if chunk.entity_path == "/world/robot" and not chunk.is_static:
            rb = chunk.to_record_batch()
            assert "duration" in str(rb.schema.field("time").type)
            t = rb.column("time").cast("int64").to_numpy()
            np.testing.assert_array_equal(t, ts[np.asarray(rb.column("frame").to_pylist())] - ts[0])
            return
    raise AssertionError("no /world/robot chunk")
