"""learn/splits.py: session splits and time-block splits with a guard gap."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from terrainstudio.learn.splits import split_by_session, split_by_time_blocks


def test_split_by_session_by_name_or_path(tmp_path):
    sessions = [tmp_path / "a", tmp_path / "b", tmp_path / "c"]
    assert split_by_session(sessions, val=["b"]) == ([sessions[0], sessions[2]], [sessions[1]])
    assert split_by_session(sessions, val=[tmp_path / "c"]) == (sessions[:2], [sessions[2]])
    assert split_by_session([str(s) for s in sessions], val=[]) == ([str(s) for s in sessions], [])


def test_split_by_session_errors(tmp_path):
    sessions = [tmp_path / "a", tmp_path / "b"]
    with pytest.raises(ValueError, match="'zz' is not among the sessions"):
        split_by_session(sessions, val=["zz"])
    with pytest.raises(ValueError, match="no training session"):
        split_by_session(sessions, val=["a", "b"])
    with pytest.raises(ValueError, match="listed twice"):
        split_by_session([tmp_path / "a", str(tmp_path / "a")], val=[])


def neighbours_across(train, val, n) -> int:
    """Pairs of keyframes adjacent in time order with one in train and the other in val."""
    side = np.full(n, -1)
    side[train], side[val] = 0, 1
    return sum(1 for i in range(n - 1) if {side[i], side[i + 1]} == {0, 1})


@pytest.mark.parametrize("n,block_len,gap", [(100, 8, 1), (57, 5, 2), (20, 3, 0), (40, 10, 3)])
def test_time_blocks_keep_a_guard_gap(n, block_len, gap):
    for seed in range(5):
        tr, va = split_by_time_blocks(np.arange(n), val_fraction=0.25, block_len=block_len, gap=gap, seed=seed)
        assert not set(tr) & set(va) and len(tr) and len(va)
        # validation is made of whole blocks; every train keyframe is more than gap places away
        assert all(np.abs(va - t).min() > gap for t in tr)
        if gap >= 1:
            assert neighbours_across(tr, va, n) == 0
        dropped = n - len(tr) - len(va)
        assert dropped <= 2 * gap * len(va)
        blocks = set(va // block_len)
        assert len(blocks) == min(max(round(0.25 * -(-n // block_len)), 1), -(-n // block_len) - 1)
        assert set(va) == {i for b in blocks for i in range(b * block_len, min((b + 1) * block_len, n))}


def test_time_blocks_are_deterministic_and_use_time_order():
    rng = np.random.default_rng(3)
    times = np.cumsum(rng.uniform(0.5, 1.5, 64))
    shuffled = rng.permutation(64)
    a = split_by_time_blocks(times, 0.3, 8, 1, seed=7)
    b = split_by_time_blocks(times, 0.3, 8, 1, seed=7)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert any(not np.array_equal(x, y) for x, y in zip(a, split_by_time_blocks(times, 0.3, 8, 1, seed=8)))
    # positions refer to the input: the same keyframes when the input is shuffled
    tr, va = split_by_time_blocks(times[shuffled], 0.3, 8, 1, seed=7)
    assert sorted(shuffled[tr]) == list(a[0]) and sorted(shuffled[va]) == list(a[1])
    assert tr.dtype == np.int64


def test_time_blocks_edge_cases():
    tr, va = split_by_time_blocks(np.arange(10), val_fraction=0.0)
    assert list(tr) == list(range(10)) and len(va) == 0
    with pytest.raises(ValueError, match="too few to split"):
        split_by_time_blocks(np.arange(5), 0.2, block_len=8)
    with pytest.raises(ValueError, match="val_fraction"):
        split_by_time_blocks(np.arange(50), 1.0)
    with pytest.raises(ValueError, match="no training keyframe"):
        split_by_time_blocks(np.arange(4), 0.5, block_len=2, gap=2)
    with pytest.raises(ValueError, match="finite"):
        split_by_time_blocks([0.0, np.nan, 1.0], 0.5, block_len=1)
