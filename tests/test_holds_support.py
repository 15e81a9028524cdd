"""The climbing-wall test session of :mod:`terrainstudio.testing.wall` reads back as written."""

from __future__ import annotations

import numpy as np

from terrainstudio.sessions import SessionReader
from terrainstudio.testing.wall import make_wall_session, wall_truth


def test_wall_session_reads_back(tmp_path):
    r = SessionReader(make_wall_session(tmp_path))
    assert r.cameras == ["arm"]
    assert np.array_equal(r.truth_holds("arm", 1), wall_truth())
    assert np.allclose(r.camera_tilt("arm"), [0.2, 0.5])
    d = r.depth("arm", 0)
    assert d.shape == (480, 640) and np.isnan(d[0, 0]) and abs(d[470, 630] - 2.96875) < 1e-3
