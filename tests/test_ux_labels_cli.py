"""Issue 19 points 2 and 12: one default label store per data folder that every command and
``serve`` find the same way, one option name (``--db``), an error (not an empty export) when the
store is missing; and a strict label CSV import (an empty file, negative times and a ``class``
that disagrees with its ``class_id`` are refused with a clear message), in the CLI and over HTTP."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from terrainstudio.cli import app
from terrainstudio.labels.store import LabelStore
from terrainstudio.sessions import SessionReader
from terrainstudio.testing.striped import make_striped_session

run = CliRunner().invoke


@pytest.fixture()
def data(tmp_path):
    s = make_striped_session(tmp_path, "walk", n_frames=120, image_every=40)
    return tmp_path, s, SessionReader(s).timestamps


def test_one_default_store_and_an_error_when_missing(data):
    d, s, ts = data
    # no store yet: an error (exit 2) that names the store, and no empty labels.sqlite appears
    r = run(app, ["export-labels", str(s), "--format", "csv"])
    assert r.exit_code == 2 and "labels.sqlite" in r.output, r.output
    assert not (d / "labels.sqlite").exists() and not (s / "derived" / "labels").exists()
    r = run(app, ["export-labels", str(s), "--format", "csv", "--db", str(d / "elsewhere.sqlite")])
    assert r.exit_code == 2 and "elsewhere.sqlite" in r.output
    # the server's store (<data-dir>/labels.sqlite) is the one the commands find by default
    from terrainstudio.server import create_app

    with TestClient(create_app(d, start_viser=False)) as c:
        v = c.get("/api/sessions/walk/labels").json()["version"]
        r = c.post("/api/sessions/walk/labels/edits", json={"op": "insert", "frame": 30, "class_id": 3, "base_version": v, "client_id": "t"})
        assert r.status_code == 200, r.text
    r = run(app, ["export-labels", str(s), "--format", "csv"])
    assert r.exit_code == 0, r.output
    text = (s / "derived" / "labels" / "walk_transitions.csv").read_text()
    assert f"walk,{int(ts[30])}," in text
    # one option name: log-rerun's old --labels is gone (a usage error, not a silent 0 transitions)
    rrd = str(d / "x.rrd")
    r = run(app, ["log-rerun", str(s), "-o", rrd, "--labels", str(d / "labels.sqlite")])
    assert r.exit_code == 2 and "No such option" in r.output and "--labels" in r.output, r.output
    r = run(app, ["log-rerun", str(s), "-o", rrd, "--db", str(d / "missing.sqlite")])
    assert r.exit_code == 2 and "missing.sqlite" in r.output


def test_strict_csv_import(data, tmp_path):
    d, s, ts = data
    db = d / "labels.sqlite"
    good = tmp_path / "good.csv"
    good.write_text(f"t_start,class\n{int(ts[0])},asphalt\n{int(ts[60])},grass\n")
    r = run(app, ["import-labels", str(s), str(good)])
    assert r.exit_code == 0, r.output
    before = LabelStore(db).transitions("walk")
    assert len(before) == 2

    def refused(text: str, *words: str, extra=()):
        f = tmp_path / f"in{len(list(tmp_path.glob('in*.csv')))}.csv"
        f.write_text(text)
        r = run(app, ["import-labels", str(s), str(f), *extra])
        assert r.exit_code == 2, r.output
        for w in words:
            assert w in r.output, r.output
        assert LabelStore(db).transitions("walk") == before  # nothing changed
        return f

    # a header-only file would delete every transition: refused unless asked for
    empty = refused("t_start,class\n", "no", "--replace-with-empty")
    # negative times are a mistake, not frame 0
    refused(f"t_start,class\n-5,asphalt\n{int(ts[10])},grass\n", "t_start", "-5", ">= 0")
    # a class that disagrees with its class_id: neither silently wins
    refused(f"t_start,class,class_id\n{int(ts[5])},grass,1\n", "disagree", "grass", "class_id")
    # agreeing columns are fine; an explicit --replace-with-empty empties the session
    ok = tmp_path / "ok.csv"
    ok.write_text(f"t_start,class,class_id\n{int(ts[5])},grass,3\n")
    assert run(app, ["import-labels", str(s), str(ok)]).exit_code == 0
    assert [(t.frame, t.class_id) for t in LabelStore(db).transitions("walk")] == [(5, 3)]
    r = run(app, ["import-labels", str(s), str(empty), "--replace-with-empty"])
    assert r.exit_code == 0, r.output
    assert LabelStore(db).transitions("walk") == []


def test_strict_csv_import_over_http(data):
    d, s, ts = data
    from terrainstudio.server import create_app

    with TestClient(create_app(d, start_viser=False)) as c:
        def imp(text, **q):
            v = c.get("/api/sessions/walk/labels").json()["version"]
            return c.post("/api/sessions/walk/labels/import", content=text, headers={"Content-Type": "text/csv"},
                          params={"base_version": v, **q})

        assert imp(f"t_start,class\n{int(ts[0])},asphalt\n").status_code == 200
        for text, word in [("t_start,class\n", "replace_with_empty"), ("t_start,class\n-1,asphalt\n", ">= 0"),
                           (f"t_start,class,class_id\n{int(ts[0])},asphalt,3\n", "disagree")]:
            r = imp(text)
            assert r.status_code == 400 and word in r.json()["detail"], r.text
        assert len(c.get("/api/sessions/walk/labels").json()["transitions"]) == 1
        r = imp("t_start,class\n", replace_with_empty="true")
        assert r.status_code == 200 and r.json()["transitions"] == []
