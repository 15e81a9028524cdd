"""The service layer: the Workspace and its one job service (kinds, status vocabulary, progress,
cancel, errors kept with the job), used the same way by the CLI and the server."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from terrainstudio.workspace import (
    JOB_STATUSES,
    Conflict,
    InvalidRequest,
    InvalidSessionId,
    JobContext,
    JobKind,
    JobNotFound,
    JobService,
    NotFound,
    SessionNotFound,
    Workspace,
)


@pytest.fixture()
def service():
    js = JobService()
    yield js
    js.shutdown()


def _count(ctx: JobContext, params: dict) -> dict:
    for i in range(params["n"]):
        ctx.check_cancelled()
        time.sleep(params.get("sleep", 0.0))
        ctx.progress("counting", i + 1, params["n"])
    if params.get("fail"):
        raise ValueError("asked to fail")
    return {"counted": params["n"]}


def test_a_new_job_kind_is_added_in_one_place(service):
    service.register_kind(JobKind("count", _count, title=lambda p: f"count to {p['n']}"))
    job = service.submit("count", params={"n": 5})
    assert service.wait(job.id, 10).status == "done"
    j = job.to_json()
    assert j["result"] == {"counted": 5} and j["progress"] == 1.0 and (j["done"], j["total"]) == (5, 5)
    assert j["title"] == "count to 5" and j["kind"] == "count" and j["status"] in JOB_STATUSES
    assert service.get(job.id) is job and service.list(kind="count") == [job]
    with pytest.raises(ValueError, match="already registered"):
        service.register_kind(JobKind("count", _count))
    with pytest.raises(InvalidRequest, match="count"):
        service.submit("nosuch")
    with pytest.raises(JobNotFound):
        service.get("j999")


def test_status_vocabulary_failure_and_cancel(service):
    service.register_kind(JobKind("count", _count))
    failed = service.submit("count", params={"n": 2, "fail": True})
    assert service.wait(failed.id, 10).status == "failed"
    assert failed.error == "ValueError: asked to fail" and failed.finished_at is not None
    # one lane: a long job occupies it, a queued one is cancelled before it starts
    slow = service.submit("count", params={"n": 200, "sleep": 0.01})
    queued = service.submit("count", params={"n": 1})
    assert queued.status == "queued"
    service.cancel(queued.id)
    assert queued.status == "cancelled" and queued.finished_event.is_set()
    # a running job stops at its next check
    t0 = time.time()
    while slow.status != "running" and time.time() - t0 < 10:
        time.sleep(0.01)
    service.cancel(slow.id)
    assert service.wait(slow.id, 10).status == "cancelled" and slow.done < 200
    assert {j.status for j in service.list()} <= set(JOB_STATUSES)


def test_lanes_run_beside_each_other_and_one_per_session(service):
    gate = threading.Event()

    def blocked(ctx, params):
        assert gate.wait(10)
        return "ok"

    service.register_kind(JobKind("block", blocked, one_per_session="conflict"))
    service.register_kind(JobKind("again", blocked, one_per_session="returns"))
    service.register_kind(JobKind("count", _count))
    a = service.submit("block", "s1")
    with pytest.raises(Conflict, match="already"):
        service.submit("block", "s1")
    b = service.submit("block", "s2")  # another session: queued behind a in the same lane
    r1 = service.submit("again", "s1")
    assert service.submit("again", "s1") is r1
    c = service.submit("count", params={"n": 3})  # another lane runs while "block" waits
    assert service.wait(c.id, 10).status == "done" and a.status == "running"
    gate.set()
    for j in (a, b, r1):
        assert service.wait(j.id, 10).status == "done"
    assert service.submit("block", "s1").id != a.id  # the finished job no longer blocks


def test_listeners_and_on_done(service):
    seen, done = [], []
    service.add_listener(lambda j: seen.append((j.id, j.status)))
    service.register_kind(JobKind("count", _count, on_done=lambda j: done.append(j.id)))
    ok = service.submit("count", params={"n": 1})
    bad = service.submit("count", params={"n": 1, "fail": True})
    service.wait(ok.id, 10), service.wait(bad.id, 10)
    time.sleep(0.05)
    assert (ok.id, "done") in seen and (bad.id, "failed") in seen and done == [ok.id]


def test_follow_shows_a_tqdm_bar(service, capsys):
    service.register_kind(JobKind("count", _count))
    job = service.follow(service.submit("count", params={"n": 3, "sleep": 0.05}), desc="counting")
    assert job.status == "done"
    err = capsys.readouterr().err
    assert "counting" in err and "3/3" in err


def test_workspace_sessions_and_errors(small_session):
    ws = Workspace(small_session.parent)
    try:
        assert ws.reader("run").n_frames == 30 and ws.canonical_id("run") == "run"
        with pytest.raises(InvalidSessionId):
            ws.reader("../etc")
        with pytest.raises(SessionNotFound):
            ws.reader("nope")
        with pytest.raises(InvalidRequest, match="method"):
            ws.submit_inference("run", "nosuch")
        with pytest.raises(NotFound, match="frames"):
            ws.submit_inference("run", "li", frames=[999])
        assert set(ws.jobs.kinds()) >= {"infer", "propagate", "rerun", "import"}
        assert ws.db_path == small_session.parent / "labels.sqlite"
        with pytest.raises(InvalidRequest, match="existing folder"):
            Workspace(small_session / "nope")
    finally:
        ws.close()


def test_cli_and_workspace_compute_the_same_results(small_session, copy_session):
    """``terrainstudio infer`` runs through the same Workspace methods as the API: the results the
    CLI cached are the ones a Workspace reads."""
    from terrainstudio.cli import app
    from terrainstudio.core.gapfill import fill_linear

    s = copy_session(small_session)
    res = CliRunner().invoke(app, ["infer", str(s), "--method", "li", "-q"])
    assert res.exit_code == 0, res.output
    ws = Workspace(s.parent)
    try:
        r = ws.results("run")
        assert r["cached"]["maps"]["li"] == 2
        job = ws.submit_inference("run", "li")
        assert ws.jobs.wait(job.id, 60).status == "done" and job.info["cached"] == 2 and job.total == 0
        hm = ws.cached_maps("run", 1)["li"]
        np.testing.assert_allclose(hm.elevation, fill_linear(ws.reader("run").input_heightmap(1).elevation), equal_nan=True)
    finally:
        ws.close()


def test_propagation_and_recording_are_jobs(small_session, copy_session):
    from terrainstudio.viz.rerun_log import RerunLogConfig

    s = copy_session(small_session)
    ws = Workspace(s.parent)
    try:
        changed = []
        ws.on_session_changed(lambda sid, what: changed.append((sid, what)))
        store = ws.label_store
        cls = store.classes()[0].id
        store.insert_transition("run", 0, int(ws.reader("run").timestamps[0]), cls, base_version=0)
        prop = ws.submit_propagation("run")
        assert ws.jobs.wait(prop.id, 120).status == "done", prop.error
        assert prop.kind == "propagate" and prop.result["version"] == 1 and (s / "derived" / "labels" / "propagation.json").is_file()
        rec = ws.submit_recording("run", RerunLogConfig(frames=(0, 10)))
        with pytest.raises(Conflict):
            ws.submit_recording("run", RerunLogConfig(frames=(0, 10)))
        assert ws.jobs.wait(rec.id, 120).status == "done", rec.error
        assert ws.recordings("run")[-1]["name"] == rec.result["file"]
        assert ws.recording_path("run").name == rec.result["file"]
        with pytest.raises(NotFound):
            ws.recording_path("run", "../labels.sqlite")
        time.sleep(0.05)
        assert ("run", "labels") in changed
    finally:
        ws.close()


def test_import_is_a_job(tmp_path):
    import cv2

    data = tmp_path / "data"
    data.mkdir()
    raster = tmp_path / "steps.png"
    img = np.zeros((40, 60), np.uint16)
    img[:, 30:] = 20000
    cv2.imwrite(str(raster), img)
    ws = Workspace(data)
    try:
        job = ws.submit_import("dem", raster, resolution=0.05, height_range=0.5)
        assert ws.jobs.wait(job.id, 120).status == "done", job.error
        sid = job.result["session_id"]
        r = ws.reader(sid)
        assert r.n_frames == 1 and ws.sessions.scan()[0][0][0] == sid
        with pytest.raises(InvalidRequest, match="inside the data folder"):
            ws.submit_import("dem", raster, out=tmp_path)
        with pytest.raises(InvalidRequest, match="importer"):
            ws.submit_import("nosuch", raster)
    finally:
        ws.close()


def test_export_labels_without_a_store_is_an_error(small_session, copy_session):
    from terrainstudio.cli import app

    s = copy_session(small_session)
    res = CliRunner().invoke(app, ["export-labels", str(s), "--format", "csv"])
    assert res.exit_code == 2 and "label store" in res.output, res.output
    assert not (s.parent / "labels.sqlite").exists()  # nothing created silently
