"""core.folders.expand_folders: an item folder, a folder of items (sorted, filtered), and the errors."""

from __future__ import annotations

import pytest

from terrainstudio.core.folders import expand_folders


def _item(p, marker="card.json", text="{}"):
    p.mkdir(parents=True)
    (p / marker).write_text(text)
    return p


def test_items_folders_of_items_filter_and_errors(tmp_path):
    a = _item(tmp_path / "one")
    b, c = _item(tmp_path / "many" / "b"), _item(tmp_path / "many" / "a", text='{"task": "x"}')
    (tmp_path / "many" / "not_an_item").mkdir()
    (tmp_path / "empty").mkdir()
    assert expand_folders([a, tmp_path / "many"], "card.json", "checkpoint") == [a, c, b]
    assert expand_folders([str(tmp_path / "many")], "card.json", "checkpoint", keep=lambda q: "task" in (q / "card.json").read_text()) == [c]
    assert expand_folders([a], "card.json", "checkpoint", keep=lambda q: False) == [a]  # an item itself is kept
    with pytest.raises(ValueError, match=r"--data .*empty: neither a session \(no manifest.json\) nor a folder of them"):
        expand_folders([tmp_path / "empty"], "manifest.json", "session", option="--data ")
    with pytest.raises(ValueError, match="no such folder"):
        expand_folders([tmp_path / "missing"], "card.json", "checkpoint")
    assert expand_folders([tmp_path / "missing"], "card.json", "checkpoint", missing_ok=True) == [tmp_path / "missing"]
