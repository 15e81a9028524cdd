"""CoT per stride (doc 003 eq. 1) against an independent per-stride loop; the derived signal; clear errors."""

from pathlib import Path

import numpy as np
import pytest

from terrainstudio.learn.cot.signal import G, CotSignalError, cot_per_stride, read_cot_signal, write_cot_signal
from terrainstudio.sessions import SessionReader, SessionWriter

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "terrain_patches"


def test_cot_per_stride_matches_loop():
    r = SessionReader(SAMPLE)
    sig = cot_per_stride(r)
    assert sig.window == "stride" and len(sig) > 10
    t = (r.timestamps - r.timestamps[0]) / 1e9
    c = r.foot_contact[:, 0]
    touch = [k for k in range(1, len(c)) if c[k] and not c[k - 1]]
    assert list(sig.start) == touch[:-1] and list(sig.end) == touch[1:]
    dt = np.append(np.diff(t), t[-1] - t[-2])
    m = r.robot().total_mass
    for s, (a, b) in enumerate(zip(touch[:-1], touch[1:])):
        e = sum(r.power[k] * dt[k] for k in range(a, b))
        d = sum(np.hypot(*r.velocity[k, :2]) * dt[k] for k in range(a, b))
        assert sig.cot[s] == pytest.approx(e / (m * G * d), rel=1e-12)
    # the simulator's power model: CoT = material cost + idle share P0 / (m g v) (asphalt, 0.45) on flat ground
    idle = 40.0 / (m * G * sig.speed)
    assert np.median(sig.cot - idle) == pytest.approx(0.45, abs=0.08)


def test_derived_signal_round_trip(copy_session):
    path = copy_session(SAMPLE)
    before = sorted(p.relative_to(path) for p in path.rglob("*") if "derived" not in p.parts)
    r = SessionReader(path)
    out = write_cot_signal(r)
    assert out.parent.parent == r.derived_dir
    back = read_cot_signal(out)
    np.testing.assert_array_equal(back.cot, cot_per_stride(r).cot)
    after = sorted(p.relative_to(path) for p in path.rglob("*") if "derived" not in p.parts)
    assert before == after  # the raw recording is untouched


def test_session_without_power_gets_a_clear_message(tmp_path):
    N = 40
    t = np.arange(N, dtype=np.int64) * 50_000_000
    pose = np.zeros((N, 6))
    pose[:, 0] = np.linspace(0, 2, N)
    with SessionWriter(tmp_path, "nopower", robot="quadruped") as w:
        w.set_frames(t, pose)
    r = SessionReader(tmp_path / "nopower")
    with pytest.raises(CotSignalError, match=r"needs the power and the velocity.*no power \(frames/power.npy\) and no velocity"):
        cot_per_stride(r)


def test_signals_route_plots_the_cot_per_stride(copy_session):
    """The CoT per stride is a series of GET /signals (plotted under the timeline), held over each stride."""
    from fastapi.testclient import TestClient

    from terrainstudio.server import create_app

    path = copy_session(SAMPLE)
    c = TestClient(create_app(path.parent, start_viser=False))
    s = c.get("/api/sessions/terrain_patches/signals").json()
    sig = cot_per_stride(SessionReader(path))
    assert len(s["cot"]) == len(s["t_s"])
    for k in (0, sig.start[0], sig.start[3] + 1, sig.end[-1] - 1):
        st = np.flatnonzero((sig.start <= k) & (k < sig.end))
        assert (s["cot"][k] is None) if len(st) == 0 else s["cot"][k] == pytest.approx(sig.cot[st[0]])
