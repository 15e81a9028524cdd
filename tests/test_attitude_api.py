"""Doc 002 inference on demand: workspace functions and the HTTP routes (docs/HTTP_API.md)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient

from _attitude_support import attitude_workspace


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    from terrainstudio.server import create_app

    with attitude_workspace(tmp_path_factory.mktemp("att_api")) as (ws, data), TestClient(create_app(ws, start_viser=False)) as c:
        c.ws = ws
        yield c, data


def _wait_job(c, job_id: str) -> dict:
    """The job once the server reports it finished (the service's own wait, then its JSON)."""
    c.ws.jobs.wait(job_id, timeout=300)
    return c.get(f"/api/jobs/{job_id}").json()


def test_series_has_measured_and_predicted_curves_and_danger_bands(client):
    c, data = client
    r = c.get("/api/sessions/indoor_obstacles/attitude", params={"model": "attitude_small", "distance_cm": 30})
    assert r.status_code == 200, r.text
    s = r.json()
    assert s["methods"] == ["linear", "pwc", "gp"] and s["method"] == "gp"
    n = len(s["t_s"])
    assert len(s["measured"]["pitch"]) == n == 300
    m = len(s["frame"])
    assert 100 < m < n and all(len(s["predicted"][k]["pitch"]) == m for k in s["methods"])
    # the arrival frame is 30 cm further by travelled distance; predictions near the measurement there
    arr = np.array(s["arrival_frame"])
    ok = arr >= 0
    err = np.array(s["predicted"]["gp"]["pitch"])[ok] - np.array(s["measured"]["pitch"])[arr[ok]]
    assert np.sqrt(np.mean(err**2)) < 10.0
    assert s["danger"] == []  # nothing near 45 / 35 deg in the sample run
    tight = c.get("/api/sessions/indoor_obstacles/attitude", params={"model": "attitude_small", "pitch_limit_deg": 10}).json()
    assert tight["danger"] and all(a <= b for a, b in tight["danger"])
    p = np.array(tight["predicted"]["gp"]["pitch"])
    f = np.array(tight["frame"])
    flagged = set(f[np.abs(p) > 10].tolist())
    assert flagged and all(any(a <= k <= b for a, b in tight["danger"]) for k in flagged)
    cached = list((data / "indoor_obstacles" / "derived" / "attitude").glob("attitude_small-*/d3.json"))
    assert len(cached) == 1 and json.loads(cached[0].read_text())["frame"] == s["frame"]


def test_prediction_over_the_run_is_a_job_whose_result_is_cached_and_served(client):
    c, data = client
    r = c.post("/api/sessions/indoor_obstacles/attitude/predict", json={"model": "attitude_small", "distance_cm": 20})
    assert r.status_code == 202, r.text
    job = _wait_job(c, r.json()["job_id"])
    assert job["kind"] == "predict_attitude" and job["status"] == "done", job
    assert job["stage"] == "predict" and job["done"] == job["total"] == job["result"]["frames"] > 100
    assert job["result"]["cached"] is False and job["result"]["distance_cm"] == 20
    cache = data / "indoor_obstacles" / job["result"]["cache"]
    assert cache.is_file() and cache.name == "d2.json"
    listed = c.get("/api/jobs", params={"session_id": "indoor_obstacles", "kind": "predict_attitude"}).json()["jobs"]
    assert job["id"] in [j["id"] for j in listed]
    # the series is served from the job's cache (no second job, the file untouched)
    stamp = cache.stat().st_mtime_ns
    s = c.get("/api/sessions/indoor_obstacles/attitude", params={"model": "attitude_small", "distance_cm": 20}).json()
    assert s["frame"] == json.loads(cache.read_text())["frame"] and len(s["frame"]) == job["result"]["frames"]
    assert cache.stat().st_mtime_ns == stamp
    assert len(c.get("/api/jobs", params={"session_id": "indoor_obstacles", "kind": "predict_attitude"}).json()["jobs"]) == len(listed)
    # the same request again: a job that finds the cache
    again = _wait_job(c, c.post("/api/sessions/indoor_obstacles/attitude/predict", json={"model": "attitude_small", "distance_cm": 20}).json()["job_id"])
    assert again["status"] == "done" and again["result"]["cached"] is True
    # bad requests fail before a job is queued
    assert c.post("/api/sessions/terrain_patches/attitude/predict", json={}).status_code == 422
    assert c.post("/api/sessions/indoor_obstacles/attitude/predict", json={"distance_cm": 25}).status_code == 422
    assert c.post("/api/sessions/indoor_obstacles/attitude/predict", json={"model": "nope"}).status_code == 404


def test_a_cancelled_prediction_job_stops_and_writes_no_cache(client):
    from terrainstudio.workspace.attitude import _run_predict
    from terrainstudio.workspace.jobs import Cancelled, Job, JobContext

    c, data = client
    job = Job(id="jx", kind="predict_attitude", session_id="indoor_obstacles", params={"model": "attitude_small", "distance_cm": 70})
    seen = []
    ctx = JobContext(job)
    real = ctx.progress

    def progress(stage, done, total):  # cancel as soon as the job reports its first stage
        seen.append(stage)
        real(stage, done, total)
        job.cancel_event.set()

    ctx.progress = progress
    with pytest.raises(Cancelled):
        _run_predict(c.ws, ctx, job.params)
    assert seen and "predict" not in seen[1:]
    assert not list((data / "indoor_obstacles" / "derived" / "attitude").glob("attitude_small-*/d7.json"))


def test_advisor_gives_five_modes_and_marks_the_safest(client):
    c, _ = client
    r = c.get("/api/sessions/indoor_obstacles/attitude/advice", params={"model": "attitude_small", "frame": 120})
    assert r.status_code == 200, r.text
    a = r.json()
    assert [m["mode"] for m in a["modes"]] == [1, 2, 3, 4, 5]
    risk = {m["mode"]: m["risk"] for m in a["modes"]}
    assert a["safest"] == min(risk, key=risk.get)
    assert all(m["physics"] is None or abs(m["physics"]["pitch_deg"]) < 90 for m in a["modes"])
    assert {m["name"] for m in a["modes"]} >= {"compact", "front_obstacle"}


def test_other_robot_and_bad_input_get_clear_messages(client):
    c, _ = client
    r = c.get("/api/sessions/terrain_patches/attitude")
    assert r.status_code == 422 and "tracked robot with flipper modes" in r.json()["detail"] and "quadruped" in r.json()["detail"]
    assert c.get("/api/sessions/indoor_obstacles/attitude", params={"distance_cm": 35}).status_code == 422
    assert c.get("/api/sessions/indoor_obstacles/attitude", params={"model": "nope"}).status_code == 404
    assert c.get("/api/sessions/indoor_obstacles/attitude/advice", params={"frame": 10_000}).status_code == 422
    models = c.get("/api/attitude/models").json()["models"]
    assert "attitude_small" in [m["name"] for m in models]


def test_log_attitude_writes_a_rerun_recording(client, tmp_path):
    from rerun.chunk import RrdReader
    from typer.testing import CliRunner

    from terrainstudio.cli import app

    _, data = client
    out = tmp_path / "att.rrd"
    res = CliRunner().invoke(app, ["log-attitude", str(data / "indoor_obstacles"), "--out", str(out), "--model", "attitude_small", "--every", "50"])
    assert res.exit_code == 0, res.output
    assert "advised" in res.output and out.stat().st_size > 1000
    entities = {c.entity_path for c in RrdReader(out).stream()}
    assert {"/plots/attitude_ahead/pitch/predicted/gp", "/plots/attitude_ahead/roll/measured", "/log/mode_advisor"} <= entities
    bad = CliRunner().invoke(app, ["log-attitude", str(data / "terrain_patches"), "--out", str(tmp_path / "x.rrd")])
    assert bad.exit_code == 2 and "tracked robot" in bad.output
