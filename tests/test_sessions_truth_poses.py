"""True (noise-free) poses stored as truth: writer, reader, validator (truth/frame_pose.npy)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from terrainstudio.sessions import SessionReader, SessionWriter, validate_session

REL = "truth/frame_pose.npy"


def _poses(n: int = 30, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t_ns = np.arange(n, dtype=np.int64) * 100_000_000
    true = np.zeros((n, 6))
    true[:, 0] = np.linspace(0.0, 3.0, n)
    true[:, 5] = np.linspace(-0.5, 0.5, n)
    rec = true + rng.normal(0.0, 0.01, true.shape)
    return t_ns, rec, true


def _write(root: Path, name: str, truth: bool = True) -> Path:
    t_ns, rec, true = _poses()
    with SessionWriter(root, name, robot="tracked_flippers") as w:
        w.set_frames(t_ns, rec)
        if truth:
            w.set_truth_poses(true)
    return w.path


def test_truth_poses_round_trip(tmp_path):
    _, rec, true = _poses()
    path = _write(tmp_path, "with_truth")
    r = SessionReader(path, validate="full")
    assert r.truth_poses is not None and r.truth_poses.dtype == np.float64
    np.testing.assert_array_equal(np.asarray(r.truth_poses), true)
    np.testing.assert_array_equal(np.asarray(r.poses), rec)  # the recorded poses stay apart
    m = r.manifest
    assert m["files"][REL] == {"dtype": "float64", "shape": [30, 6], "truth": True}
    assert REL in m["truth"]["files"] and m["truth"]["present"] is True
    assert validate_session(path) == []


def test_truth_poses_absent_is_none(tmp_path):
    r = SessionReader(_write(tmp_path, "no_truth", truth=False))
    assert r.truth_poses is None


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((30, 5)), r"pose: expected shape \(30, 6\), found \(30, 5\)"),
        (np.zeros((29, 6)), r"pose: expected shape \(30, 6\), found \(29, 6\)"),
        (np.full((30, 6), np.nan), r"pose: expected finite true poses, found 30 frames"),
    ],
)
def test_writer_refuses_bad_truth_poses(tmp_path, bad, match):
    t_ns, rec, _ = _poses()
    with SessionWriter(tmp_path, "bad", robot="tracked_flippers") as w:
        w.set_frames(t_ns, rec)
        with pytest.raises(ValueError, match=match):
            w.set_truth_poses(bad)


def test_writer_needs_frames_first(tmp_path):
    with SessionWriter(tmp_path, "early", robot="tracked_flippers") as w:
        with pytest.raises(ValueError, match="set_frames"):
            w.set_truth_poses(np.zeros((3, 6)))
        t_ns, rec, _ = _poses()
        w.set_frames(t_ns, rec)


def _break(path: Path, arr: np.ndarray) -> None:
    """Overwrite the truth poses and list the new dtype / shape, so only the format check fails."""
    np.save(path / REL, arr)
    m = json.loads((path / "manifest.json").read_text())
    m["files"][REL].update(dtype=str(arr.dtype), shape=list(arr.shape))
    (path / "manifest.json").write_text(json.dumps(m))


@pytest.mark.parametrize(
    "case, field, found",
    [
        ("shape", "shape", "(30, 5)"),
        ("rows", "shape", "(31, 6)"),
        ("dtype", "dtype", "float32"),
        ("nan", "values", "1 frames with NaN/inf, first at frame 7"),
        ("inf", "values", "2 frames with NaN/inf, first at frame 3"),
    ],
)
def test_validator_checks_truth_poses(tmp_path, case, field, found):
    path = _write(tmp_path, f"broken_{case}")
    true = np.load(path / REL)
    arr = {
        "shape": lambda: true[:, :5].copy(),
        "rows": lambda: np.concatenate([true, true[-1:]]),
        "dtype": lambda: true.astype(np.float32),
        "nan": lambda: np.where(np.arange(30)[:, None] == 7, np.nan, true),
        "inf": lambda: np.where(np.isin(np.arange(30), [3, 9])[:, None] & (np.arange(6) == 2), np.inf, true),
    }[case]()
    _break(path, arr)
    problems = [p for p in validate_session(path) if p.severity == "error"]
    assert len(problems) == 1, problems
    p = problems[0]
    assert p.file == REL and p.field == field and found in p.found, p
    if field == "shape":
        assert "N=30" in p.expected and "6" in p.expected
    if field == "values":
        assert p.expected == "finite true poses"
