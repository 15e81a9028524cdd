"""CoT routes and the service side on the sample terrain_patches run and its aerial scan, with the
shipped model: CoT per stride, the CoT map (default scan and an `import clouds` survey session),
the rerun layer, a clear message for a session without power, paths kept inside the data folder."""

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from terrainstudio.server import create_app
from terrainstudio.sessions import SessionWriter

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_data"
MODEL = REPO / "models" / "cot"
BASE = "/api/sessions/terrain_patches/cot"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("cotdata")
    shutil.copytree(SAMPLE / "terrain_patches", d / "terrain_patches")
    shutil.copy(SAMPLE / "terrain_patches_aerial.laz", d / "terrain_patches_aerial.laz")
    with SessionWriter(d, "nopower", robot="quadruped") as w:
        pose = np.zeros((40, 6))
        pose[:, 0] = np.linspace(0, 2, 40)
        w.set_frames(np.arange(40, dtype=np.int64) * 50_000_000, pose)
    return d


@pytest.fixture(scope="module")
def client(data):
    return TestClient(create_app(data, start_viser=False))


def test_cot_per_stride(client):
    r = client.get(BASE)
    assert r.status_code == 200, r.text
    s = r.json()
    assert s["window"] == "stride" and len(s["cot"]) > 10 and s["mass_kg"] == 30.0
    assert 0.7 < np.median([c for c in s["cot"] if c is not None]) < 1.2  # asphalt at ~0.29 m/s (material 0.45 + idle share)


def test_session_without_power_gets_a_clear_message(client):
    r = client.get("/api/sessions/nopower/cot")
    assert r.status_code == 422
    assert "needs the power and the velocity" in r.json()["detail"] and "no power" in r.json()["detail"]
    r = client.post("/api/sessions/nopower/cot/map", json={})
    assert r.status_code == 422 and "power" in r.json()["detail"]


def _map_job(client, body) -> dict:
    """POST the map (a ``cot_map`` job: 202 with its id), wait for the job on the server, return it."""
    r = client.post(BASE + "/map", json=body)
    assert r.status_code == 202, r.text
    jid = r.json()["job_id"]
    client.app.state.ts.workspace.jobs.wait(jid, timeout=600)
    return client.get(f"/api/jobs/{jid}").json()


@pytest.mark.skipif(not (MODEL / "card.json").is_file(), reason="models/cot not trained")
def test_cot_map_and_layers(client, data):
    # before the map exists: a 404 that says what makes one, and a status that says there is none
    r = client.get(BASE + "/map")
    assert r.status_code == 404 and "no CoT map yet" in r.json()["detail"] and "POST" in r.json()["detail"]
    assert client.get(BASE + "/map/status").json() == {"available": False, "job": None}
    job = _map_job(client, {"resolution": 0.5})
    assert job["kind"] == "cot_map" and job["status"] == "done", job
    assert job["stage"] == "predicting" and job["done"] == job["total"] and job["progress"] == 1.0
    res = job["result"]
    assert res["shape"] == [60, 60] and res["cached"] is False and res["path"] == "derived/cot/map.npz"
    st = client.get(BASE + "/map/status").json()
    assert st["available"] and st["shape"] == [60, 60] and st["job"]["id"] == job["id"]
    m = client.get(BASE + "/map").json()
    cot = np.array([np.nan if c is None else c for c in m["cot"]]).reshape(m["shape"])
    assert np.isfinite(cot).mean() > 0.99 and 0.5 < np.nanmedian(cot) < 2.0
    assert m["path_mean_abs_error"] is not None and len(m["path"]["measured"]) == len(client.get(BASE).json()["cot"])
    # the raw recording is untouched: the map is under derived/
    stored = data / "terrain_patches" / "derived" / "cot" / "map.npz"
    assert stored.is_file()
    # the stored map is the cache: the same request finds it and predicts nothing
    before = stored.stat().st_mtime_ns
    again = _map_job(client, {"resolution": 0.5})
    assert again["status"] == "done" and again["result"]["cached"] is True and again["result"]["shape"] == [60, 60]
    assert stored.stat().st_mtime_ns == before
    r = client.post(BASE + "/rerun")
    assert r.status_code == 200 and r.json()["bytes"] > 10_000
    assert client.post(BASE + "/map", json={"aerial": "../../etc/passwd"}).status_code == 400
    assert client.post(BASE + "/layer", json={"tab_id": "t" * 12}).status_code == 503  # no viser in this app


@pytest.mark.skipif(not (MODEL / "card.json").is_file(), reason="models/cot not trained")
def test_cot_map_job_cancelled_while_queued(client):
    """A cot_map job waiting in the compute lane (behind a job that holds it) is cancelled before it
    runs; the job list keeps it, with the one status vocabulary."""
    import threading

    from terrainstudio.workspace.jobs import JobKind

    ws = client.app.state.ts.workspace
    release = threading.Event()
    ws.jobs.register_kind(JobKind("hold_compute_lane", lambda ctx, p: release.wait(60), lane="compute"), replace=True)
    blocker = ws.jobs.submit("hold_compute_lane")
    try:
        r = client.post(BASE + "/map", json={"resolution": 2.0})
        assert r.status_code == 202 and r.json()["status"] == "queued"
        jid = r.json()["job_id"]
        assert client.delete(f"/api/jobs/{jid}").json()["status"] == "cancelled"
    finally:
        release.set()
    ws.jobs.wait(blocker.id, timeout=60)
    ws.jobs.wait(jid, timeout=60)
    assert client.get(f"/api/jobs/{jid}").json()["status"] == "cancelled"
    assert any(j["id"] == jid for j in client.get("/api/jobs", params={"kind": "cot_map"}).json()["jobs"])


@pytest.mark.skipif(not (MODEL / "card.json").is_file(), reason="models/cot not trained")
def test_cot_map_stops_at_a_stage_when_cancelled(data, tmp_path):
    """The job's progress callback raising (what a cancel does at the next stage) stops the map
    before it is written; the stages come in order."""
    from terrainstudio.workspace.cot import compute_cot_map
    from terrainstudio.workspace.jobs import Cancelled

    shutil.copytree(data / "terrain_patches", tmp_path / "run", ignore=shutil.ignore_patterns("cot"))  # no stored map
    seen = []

    def progress(stage, done, total):
        seen.append(stage)
        if stage == "predicting":
            raise Cancelled()

    with pytest.raises(Cancelled):
        compute_cot_map(tmp_path / "run", aerial=data / "terrain_patches_aerial.laz", model=MODEL, resolution=2.0, progress=progress)
    assert not (tmp_path / "run" / "derived" / "cot" / "map.npz").exists()
    assert list(dict.fromkeys(seen)) == ["CoT per stride", "reading the scan", "features", "predicting"]


@pytest.mark.skipif(not (MODEL / "card.json").is_file(), reason="models/cot not trained")
def test_cot_map_of_an_imported_survey(client, data):
    """`terrainstudio import clouds` of the aerial scan, then the map of that survey session."""
    out = subprocess.run([sys.executable, "-m", "terrainstudio.cli", "import", "clouds", str(data / "terrain_patches_aerial.laz"),
                          "--out", str(data), "--ceiling", "0"], capture_output=True, text=True, cwd=data)
    assert out.returncode == 0, out.stderr
    job = _map_job(client, {"aerial": "terrain_patches_aerial", "resolution": 1.0})
    assert job["status"] == "done", job
    assert job["result"]["shape"] == [30, 30] and job["result"]["cached"] is False


def _synthetic_map():
    H, W = 12, 10
    cot = np.linspace(0.8, 1.6, H * W).reshape(H, W).astype(np.float32)
    cot[0, 0] = np.nan
    return {"cot": cot, "elevation": np.zeros((H, W), np.float32), "meta": {"resolution": 0.5, "origin": [-3.0, -2.5], "learner": "igmn/RGB-M/Shape"},
            "path_xy": np.array([[-2.0, -2.0], [0.0, 0.0], [1.0, 1.0]]), "path_cot": np.array([0.9, np.nan, 1.4])}


def test_viser_layer(viser_server):
    from terrainstudio.viz.cot import cot_map_geometry, remove_cot_layer, show_cot_layer

    d = _synthetic_map()
    verts, faces, vcol, pts, pcol, vr = cot_map_geometry(d)
    assert len(verts) == 120 and len(faces) == 2 * (11 * 9 - 1)  # the quad with the unknown corner is left out
    np.testing.assert_allclose(verts[0, :2], [-2.75, -2.25])  # cell centres: origin + (i + 0.5) res, axis 0 = x
    assert len(pts) == 2 and vr[0] < vr[1] and not (pcol[0] == pcol[1]).all()
    s = show_cot_layer(viser_server.scene, d)
    assert s["nodes"] == ["/cot/map", "/cot/measured"] and s["strides"] == 2
    remove_cot_layer(viser_server.scene)


def test_cli_errors_and_cot_map(data, tmp_path):
    from typer.testing import CliRunner

    from terrainstudio.cli import app

    run = CliRunner().invoke
    r = run(app, ["train", "cot", "--data", str(data / "nopower"), "--out", str(tmp_path / "m")])
    assert r.exit_code == 2 and "needs the power and the velocity" in r.output
    shutil.copytree(data / "terrain_patches", tmp_path / "run")
    r = run(app, ["evaluate", "cot", str(MODEL), "--data", str(tmp_path / "run")])
    assert r.exit_code == 2 and "expected its aerial scan" in r.output
    if (MODEL / "card.json").is_file():
        r = run(app, ["cot-map", str(tmp_path / "run"), "--aerial", str(data / "terrain_patches_aerial.laz"), "--model", str(MODEL),
                      "--resolution", "1.0", "--learner", "tree/Lab-M/Set"])
        assert r.exit_code == 0, r.output
        assert "30 x 30 cells of 1.0 m, learner tree/Lab-M/Set" in r.output
        assert (tmp_path / "run" / "derived" / "cot" / "map.npz").is_file()
