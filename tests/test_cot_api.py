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


@pytest.mark.skipif(not (MODEL / "card.json").is_file(), reason="models/cot not trained")
def test_cot_map_and_layers(client, data):
    assert client.get(BASE + "/map").status_code == 404
    r = client.post(BASE + "/map", json={"resolution": 0.5})
    assert r.status_code == 200, r.text
    assert r.json()["shape"] == [60, 60]
    m = client.get(BASE + "/map").json()
    cot = np.array([np.nan if c is None else c for c in m["cot"]]).reshape(m["shape"])
    assert np.isfinite(cot).mean() > 0.99 and 0.5 < np.nanmedian(cot) < 2.0
    assert m["path_mean_abs_error"] is not None and len(m["path"]["measured"]) == len(client.get(BASE).json()["cot"])
    # the raw recording is untouched: the map is under derived/
    assert (data / "terrain_patches" / "derived" / "cot" / "map.npz").is_file()
    r = client.post(BASE + "/rerun")
    assert r.status_code == 200 and r.json()["bytes"] > 10_000
    assert client.post(BASE + "/map", json={"aerial": "../../etc/passwd"}).status_code == 400
    assert client.post(BASE + "/layer", json={"tab_id": "t" * 12}).status_code == 503  # no viser in this app


@pytest.mark.skipif(not (MODEL / "card.json").is_file(), reason="models/cot not trained")
def test_cot_map_of_an_imported_survey(client, data):
    """`terrainstudio import clouds` of the aerial scan, then the map of that survey session."""
    out = subprocess.run([sys.executable, "-m", "terrainstudio.cli", "import", "clouds", str(data / "terrain_patches_aerial.laz"),
                          "--out", str(data), "--ceiling", "0"], capture_output=True, text=True, cwd=data)
    assert out.returncode == 0, out.stderr
    r = client.post(BASE + "/map", json={"aerial": "terrain_patches_aerial", "resolution": 1.0})
    assert r.status_code == 200, r.text
    assert r.json()["shape"] == [30, 30]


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
