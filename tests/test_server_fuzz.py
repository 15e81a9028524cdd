"""Issue 14 probes as a suite: a corpus of bad sessions (terrainstudio.testing.fuzz) must be listed
as invalid with reasons while the good one is served, and a request fuzzer over /openapi.json must
get a 4xx (never a 500) from every route, with the server still serving and nothing acknowledged lost."""

from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from terrainstudio.server import create_app
from terrainstudio.testing.fuzz import BAD_SESSIONS, build_bad_sessions, request_cases


@pytest.fixture(scope="module")
def corpus(tmp_path_factory, small_session):
    data = tmp_path_factory.mktemp("fuzz") / "data"
    build_bad_sessions(data, small_session, outside=tmp_path_factory.mktemp("outside"))
    return data


def test_bad_sessions_listed_invalid_good_one_served(corpus, monkeypatch):
    import terrainstudio.sessions.validate as V

    calls = []
    real = V.validate_session
    monkeypatch.setattr(V, "validate_session", lambda *a, **k: calls.append(a[0]) or real(*a, **k))
    with TestClient(create_app(corpus, start_viser=False)) as c:
        t0 = time.perf_counter()
        r = c.get("/api/sessions")
        cold = time.perf_counter() - t0
        assert r.status_code == 200
        body = r.json()
        assert [s["id"] for s in body["sessions"]] == ["good"]
        invalid = {b["id"]: b["problems"] for b in body["invalid"]}
        assert set(invalid) == set(BAD_SESSIONS), set(invalid) ^ set(BAD_SESSIONS)
        for sid, probs in invalid.items():
            assert probs and all(p.get("message") or p.get("expected") for p in probs), sid
        assert any("symbolic link" in p["message"] for p in invalid["link_data_outside"])
        assert any(p["field"] == "symlink" for p in invalid["link_image"])
        assert any("nested too deeply" in p["message"] for p in invalid["deep_manifest"])
        assert any("undecodable" in p["found"] for p in invalid["depth_body"])
        assert any(p["field"] == "robot.name" for p in invalid["robot_relative_path"])
        n_validated = len(calls)
        # every bad session answers a 4xx, the good one keeps working
        for sid in BAD_SESSIONS:
            for url in (f"/api/sessions/{sid}", f"/api/sessions/{sid}/labels", f"/api/sessions/{sid}/signals"):
                assert 400 <= c.get(url).status_code < 500, (sid, url)
        assert c.get("/api/sessions/good/cameras/front/frames/0").status_code == 200
        # the listing is cached by content stamp: no folder is validated again
        t0 = time.perf_counter()
        assert c.get("/api/sessions").json() == body
        warm = time.perf_counter() - t0
        assert len(calls) == n_validated and warm < cold
        print(f"/api/sessions on {len(BAD_SESSIONS) + 1} sessions: cold {cold * 1e3:.0f} ms, warm {warm * 1e3:.0f} ms")


def test_cli_on_bad_sessions_no_traceback(corpus):
    from terrainstudio.cli import app

    r = CliRunner().invoke(app, ["validate", str(corpus)])
    assert r.exit_code == 1 and "Traceback" not in r.output and "deep_manifest" in r.output
    for sid in ("deep_manifest", "depth_body", "link_array", "manifest_nan"):
        r = CliRunner().invoke(app, ["export-labels", str(corpus / sid), "--format", "csv", "--out", str(corpus.parent / "x")])
        assert r.exit_code != 0 and r.exception is None or isinstance(r.exception, SystemExit), (sid, r.output)
        assert "Traceback" not in r.output and sid in r.output, r.output
    bad_csv = corpus.parent / "bad.csv"
    for row in ("99999999999999999999999,1", "9223372036854775808,1", "1," + "9" * 5000, "-9223372036854775809,grass"):
        bad_csv.write_text("t_start,class_id\n" + row + "\n")
        r = CliRunner().invoke(app, ["import-labels", str(corpus / "good"), str(bad_csv)])
        assert r.exit_code == 2 and "Traceback" not in r.output and "CSV line 2" in r.output, r.output


def test_request_fuzzer_over_openapi(corpus):
    """Every operation of /openapi.json with bad path / query values and bad bodies: never a 500."""
    app = create_app(corpus, start_viser=True)
    with TestClient(app, raise_server_exceptions=False) as c:
        v = c.get("/api/sessions/good/labels").json()["version"]
        ok = c.post("/api/sessions/good/labels/edits", json={"op": "insert", "base_version": v, "frame": 3, "class_id": 2})
        assert ok.status_code == 200
        doc = c.get("/openapi.json").json()
        bad_path = {"*": ["..", "%2e%2e", "a" * 600, "9223372036854775808", "-1", "~", "x~..~y", "link_data_outside",
                          "deep_manifest", "%00"]}
        good = {"session_id": "good", "camera": "front", "m": "0", "job_id": "nope", "tab_id": "tabfuzz01", "frame": "0"}
        failures, n, t0 = [], 0, time.perf_counter()
        for case in request_cases(doc, bad_path, good):
            r = c.request(case["method"], case["url"], params=case["params"], content=case["content"], headers=case["headers"])
            n += 1
            if r.status_code >= 500 and r.status_code != 503:  # 503: a part not running (documented)
                failures.append((case["method"], case["url"], case["params"], (case["content"] or b"")[:80], r.status_code, r.text[:200]))
        dt = time.perf_counter() - t0
        print(f"request fuzzer: {n} requests in {dt:.1f} s")
        assert not failures, failures[:10]
        assert n > 500
        # the server keeps serving, and the acknowledged edit is still there
        assert c.get("/api/health").status_code == 200
        # (a fuzzed body may legitimately undo it, e.g. base_version true == 1: then it is on the redo stack)
        hist = c.get("/api/sessions/good/labels/history").json()
        assert [e for e in hist if e["op"] == "insert"] and hist[-1]["op"] == "insert" and hist[-1]["state"] in ("done", "undone")
        # the tab event WebSocket: binary frames, nulls and lists answer errors, the stream stays open
        with c.websocket_connect("/api/tabs/tabfuzz02/events") as ws:
            ws.send_bytes(b"\x00\x01binary")
            assert ws.receive_json()["type"] == "error"
            for msg in ('{"type": "state", "patch": {"frame": null, "layers": [1]}}', '{"type": "state", "patch": [1, 2]}',
                        '{"type": "state", "patch": {"frame": NaN}}', "[[[[", '{"type": "state", "patch": {"frame": 9223372036854775808}}'):
                ws.send_text(msg)
                assert ws.receive_json()["type"] == "error", msg


def test_random_manifest_mutations(tmp_path, small_session):
    """200 manifests with one to three random fields broken (type swaps, NaN, 2^63, deep lists,
    removed keys): the validator never stops on an internal fault nor runs long (a manifest may claim
    2^63 images), the listing answers, and every session it calls valid is served without a 500."""
    from terrainstudio.sessions.validate import validate_session
    from terrainstudio.testing.fuzz import mutate_manifests

    names = mutate_manifests(tmp_path / "data", small_session, n=200, seed=7)
    t0 = time.perf_counter()
    faults = {n: [str(p) for p in validate_session(tmp_path / "data" / n) if p.field == "validator"] for n in names}
    assert not {n: f for n, f in faults.items() if f}
    assert time.perf_counter() - t0 < 60
    with TestClient(create_app(tmp_path / "data", start_viser=False), raise_server_exceptions=False) as c:
        body = c.get("/api/sessions").json()
        assert len(body["sessions"]) + len(body["invalid"]) == len(names)
        bad = []
        for s in body["sessions"]:
            sid = s["id"]
            for u in ("", "/signals", "/frames/0", "/frames/29", "/cameras/front/frames/5", "/cameras/front/frames/5?kind=depth",
                      "/cell?frame=10&x=0&y=0", "/labels", "/holds", "/results", "/holds/front/0/image?view=depth"):
                r = c.get(f"/api/sessions/{sid}{u}")
                if r.status_code >= 500:
                    bad.append((sid, u, r.text[:200]))
        assert not bad, bad[:5]
        for b in body["invalid"]:
            assert 400 <= c.get(f"/api/sessions/{b['id']}/signals").status_code < 500


def test_robot_name_rule(tmp_path, small_session, monkeypatch):
    """robot.name: a shipped robot, or a .yaml inside the session; never a path against the working
    directory (a folder named like a shipped robot in the cwd changes nothing)."""
    import json
    import shutil

    from terrainstudio.robots.loader import robot_description_path
    from terrainstudio.sessions import SessionReader
    from terrainstudio.sessions.validate import validate_session

    s = tmp_path / "run"
    shutil.copytree(small_session, s)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "tracked_flippers").mkdir()  # would have confused a cwd-relative lookup
    assert SessionReader(s).robot().points.shape[0] > 0
    shutil.copy(robot_description_path("quadruped"), s / "my_robot.yaml")
    m = json.loads((s / "manifest.json").read_text())
    for name, ok in (("my_robot.yaml", True), ("../run/my_robot.yaml", False), (str(s / "my_robot.yaml"), False),
                     ("missing.yaml", False), ("no_such_robot", True)):
        m["robot"]["name"] = name
        (s / "manifest.json").write_text(json.dumps(m))
        errors = [p for p in validate_session(s) if p.severity == "error"]
        assert (not errors) == ok, (name, errors)
    m["robot"]["name"] = "my_robot.yaml"
    (s / "manifest.json").write_text(json.dumps(m))
    assert SessionReader(s).robot().points.shape[0] > 0
