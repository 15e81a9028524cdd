"""Label store: migrations, transitions edits, optimistic concurrency, undo / redo across reopen,
two writers in two processes, vocabulary edits."""

from __future__ import annotations

import multiprocessing as mp
import sqlite3

import numpy as np
import pytest

from terrainstudio.labels import migrations
from terrainstudio.labels.store import ConflictError, LabelError, LabelStore, TerrainClass, Transition
from terrainstudio.labels.transitions import (
    frame_classes,
    frames_at_times,
    intervals,
    transitions_from_frame_classes,
)


@pytest.fixture()
def store(tmp_path):
    return LabelStore(tmp_path / "labels.sqlite")


def test_pragmas_and_schema(store, tmp_path):
    conn = store.connect()
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    assert store.schema_version == len(migrations.MIGRATIONS)
    # reopening does not re-apply migrations and keeps data
    store.insert_transition("s", 0, 0, 1, base_version=0)
    again = LabelStore(tmp_path / "labels.sqlite")
    assert again.schema_version == len(migrations.MIGRATIONS)
    assert again.transitions("s") == [Transition(0, 0, 1)]


def test_appended_migration_is_applied_once(tmp_path, monkeypatch):
    LabelStore(tmp_path / "l.sqlite")
    extra = "CREATE TABLE extra_t (id INTEGER PRIMARY KEY, note TEXT);\nINSERT INTO extra_t(note) VALUES ('x');"
    monkeypatch.setattr("terrainstudio.labels.store.MIGRATIONS", [*migrations.MIGRATIONS, extra])
    s2 = LabelStore(tmp_path / "l.sqlite")
    s3 = LabelStore(tmp_path / "l.sqlite")
    assert s3.schema_version == len(migrations.MIGRATIONS) + 1
    assert s2.connect().execute("SELECT COUNT(*) FROM extra_t").fetchone()[0] == 1


def test_newer_schema_is_refused(tmp_path):
    LabelStore(tmp_path / "l.sqlite")
    conn = sqlite3.connect(tmp_path / "l.sqlite")
    conn.execute("PRAGMA user_version = 99")
    conn.commit()
    conn.close()
    with pytest.raises(LabelError, match="schema version"):
        LabelStore(tmp_path / "l.sqlite")


def test_default_vocabulary_doc001(store):
    assert [c.name for c in store.classes()] == ["asphalt", "path", "grass", "dirt", "sand"]
    assert [c.id for c in store.classes()] == [1, 2, 3, 4, 5]


def test_edit_operations_and_versions(store):
    st = store.insert_transition("s", 10, 100, 1, base_version=0, client_id="a")
    assert st.version == 1 and st.can_undo and not st.can_redo
    st = store.insert_transition("s", 30, 300, 2, base_version=1)
    st = store.insert_transition("s", 20, 200, 3, base_version=2)
    assert [(t.frame, t.class_id) for t in st.transitions] == [(10, 1), (20, 3), (30, 2)]
    st = store.insert_transition("s", 20, 200, 4, base_version=3)  # same frame: change class
    assert [(t.frame, t.class_id) for t in st.transitions] == [(10, 1), (20, 4), (30, 2)]
    st = store.move_transition("s", 20, 21, 210, base_version=4)
    assert st.transitions[1] == Transition(21, 210, 4)
    with pytest.raises(LabelError, match="strictly between"):
        store.move_transition("s", 21, 30, 300, base_version=5)
    with pytest.raises(LabelError, match="strictly between"):
        store.move_transition("s", 21, 10, 100, base_version=5)
    st = store.set_transition_class("s", 30, 5, base_version=5)
    assert st.transitions[-1].class_id == 5
    st = store.delete_transition("s", 10, base_version=6)
    assert [t.frame for t in st.transitions] == [21, 30] and st.version == 7
    with pytest.raises(LabelError, match="existing transition"):
        store.delete_transition("s", 10, base_version=7)
    with pytest.raises(LabelError, match="class_id"):
        store.insert_transition("s", 40, 400, 77, base_version=7)
    with pytest.raises(LabelError, match="frame"):
        store.insert_transition("s", -1, 0, 1, base_version=7)
    assert store.version("s") == 7  # refused edits change nothing
    h = store.history("s")
    assert [e.op for e in h][::-1] == ["insert", "insert", "insert", "insert", "move", "set_class", "delete"]
    assert h[-1].client_id == "a" and h[-1].created_at > 0


def test_stale_edit_is_refused_with_clear_message(store):
    store.insert_transition("s", 0, 0, 1, base_version=0)
    store.insert_transition("s", 5, 50, 2, base_version=1)
    with pytest.raises(ConflictError) as exc:
        store.insert_transition("s", 9, 90, 3, base_version=1)
    assert exc.value.current_version == 2 and exc.value.base_version == 1
    assert "version 1" in str(exc.value) and "version 2" in str(exc.value) and "reload" in str(exc.value)
    assert [t.frame for t in store.transitions("s")] == [0, 5]  # never a silent overwrite
    with pytest.raises(ConflictError):
        store.undo("s", base_version=0)


def test_undo_redo_across_reopen(store, tmp_path):
    st = store.insert_transition("s", 0, 0, 1, base_version=0)
    st = store.insert_transition("s", 10, 100, 2, base_version=st.version)
    st = store.move_transition("s", 10, 11, 110, base_version=st.version)
    reopened = LabelStore(tmp_path / "labels.sqlite")
    st = reopened.undo("s", base_version=st.version)
    assert [t.frame for t in st.transitions] == [0, 10] and st.can_redo
    st = reopened.undo("s", base_version=st.version)
    assert [t.frame for t in st.transitions] == [0]
    third = LabelStore(tmp_path / "labels.sqlite")
    st = third.redo("s", base_version=st.version)
    assert [t.frame for t in st.transitions] == [0, 10]
    # a new edit drops the redo stack
    st = third.insert_transition("s", 20, 200, 3, base_version=st.version)
    assert not st.can_redo
    with pytest.raises(LabelError, match="nothing to redo"):
        third.redo("s", base_version=st.version)
    st = third.undo("s", base_version=st.version)
    st = third.undo("s", base_version=st.version)
    st = third.undo("s", base_version=st.version)
    assert st.transitions == [] and not st.can_undo
    with pytest.raises(LabelError, match="nothing to undo"):
        third.undo("s", base_version=st.version)
    ops = [(e.op, e.state) for e in third.history("s")]
    assert ops.count(("undo", "meta")) == 5 and ("move", "discarded") in ops


def test_sessions_are_independent(store):
    store.insert_transition("a", 0, 0, 1, base_version=0)
    store.insert_transition("b", 0, 0, 2, base_version=0)
    assert store.version("a") == 1 and store.version("b") == 1
    store.undo("a", base_version=1)
    assert store.transitions("b") == [Transition(0, 0, 2)]
    assert store.sessions() == ["a", "b"]


def _writer(db, name, n, q):
    s = LabelStore(db)
    ok = conflicts = 0
    for i in range(n):
        while True:
            v = s.version("shared")
            try:
                s.insert_transition("shared", 1 + i * 2 + (name == "b"), i, 1, base_version=v, client_id=name)
                ok += 1
                break
            except ConflictError:
                conflicts += 1
    q.put((name, ok, conflicts))


def test_two_writer_processes(tmp_path):
    db = tmp_path / "labels.sqlite"
    LabelStore(db)
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_writer, args=(db, name, 25, q)) for name in "ab"]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    results = {q.get()[0]: None for _ in range(2)}
    assert set(results) == {"a", "b"}
    s = LabelStore(db)
    # every acknowledged edit is there exactly once; versions count every edit
    assert len(s.transitions("shared")) == 50
    assert s.version("shared") == 50
    clients = [e.client_id for e in s.history("shared")]
    assert clients.count("a") == 25 and clients.count("b") == 25


def test_same_base_version_two_writers(tmp_path):
    db = tmp_path / "labels.sqlite"
    a, b = LabelStore(db), LabelStore(db)
    v = a.version("s")
    a.insert_transition("s", 0, 0, 1, base_version=v, client_id="a")
    with pytest.raises(ConflictError):
        b.insert_transition("s", 0, 0, 2, base_version=v, client_id="b")
    assert b.transitions("s") == [Transition(0, 0, 1)]


def test_vocabulary_edit(store):
    store.insert_transition("s", 0, 0, 5, base_version=0)
    cl = store.set_classes([TerrainClass(5, "beach", "#FFEE00"), TerrainClass(1, "asphalt", "#333333")])
    assert [(c.id, c.name, c.color) for c in cl] == [(5, "beach", "#ffee00"), (1, "asphalt", "#333333")]
    new = store.add_class("snow", "#ffffff")
    assert new.id == 2 and store.classes()[-1] == new
    with pytest.raises(LabelError, match="used by transitions"):
        store.set_classes([TerrainClass(1, "asphalt", "#333333")])
    with pytest.raises(LabelError, match="color"):
        store.set_classes([TerrainClass(5, "beach", "yellow")])
    with pytest.raises(LabelError, match="unique names"):
        store.set_classes([TerrainClass(5, "x", "#000000"), TerrainClass(6, "x", "#000000")])
    # swapping names is fine
    cl = store.set_classes([TerrainClass(5, "asphalt", "#000000"), TerrainClass(1, "beach", "#000000")])
    assert {c.id: c.name for c in cl} == {5: "asphalt", 1: "beach"}


# ---------------------------------------------------------------- pure transition functions
def test_frame_classes_against_loop():
    rng = np.random.default_rng(0)
    n = 200
    frames = np.sort(rng.choice(n, 12, replace=False))
    tr = [Transition(int(f), int(f) * 10, int(rng.integers(1, 6))) for f in frames]
    got = frame_classes(tr[::-1], n)
    ref = np.zeros(n, np.uint8)
    for k in range(n):
        for t in tr:
            if t.frame <= k:
                ref[k] = t.class_id
    np.testing.assert_array_equal(got, ref)
    # no gaps after the first transition
    assert np.all(got[frames[0]:] > 0) and np.all(got[: frames[0]] == 0)
    back = transitions_from_frame_classes(got, np.arange(n) * 10)
    np.testing.assert_array_equal(frame_classes(back, n), got)


def test_intervals_and_times():
    ts = np.arange(10, dtype=np.int64) * 100 + 5
    iv = intervals([Transition(2, 205, 1), Transition(6, 605, 2)], ts)
    assert [(i.t_start, i.t_end, i.class_id, i.frame_start, i.frame_end) for i in iv] == [
        (205, 605, 1, 2, 5),
        (605, 906, 2, 6, 9),
    ]
    np.testing.assert_array_equal(frames_at_times(np.array([5, 6, 205, 904]), ts), [0, 1, 2, 9])
    with pytest.raises(LabelError, match="t_start"):
        frames_at_times(np.array([10_000]), ts)
    with pytest.raises(LabelError, match="no unlabelled"):
        transitions_from_frame_classes(np.array([0, 1, 0]), np.arange(3))
