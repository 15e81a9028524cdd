"""Folders given on a command line: each is one item (it holds the item's marker file) or a folder
of items (its sub-folders that hold one).

Example:
    >>> expand_folders(["sample_data"], "manifest.json", "session")      # doctest: +SKIP
    [PosixPath('sample_data/climbing_wall'), PosixPath('sample_data/indoor_obstacles'), ...]
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterable

__all__ = ["expand_folders"]


def expand_folders(paths: Iterable, marker: str, what: str, keep: Callable[[Path], bool] | None = None,
                   missing_ok: bool = False, option: str = "") -> list[Path]:
    """The item folders of ``paths``, in order (sub-folders sorted by name).

    Args:
        paths: folders (str or Path).
        marker: the file an item folder holds (``manifest.json``: a session; ``card.json``: a checkpoint).
        what: the item's name in messages (``"session"``, ``"hold checkpoint"``).
        keep: only sub-folders for which this is true count (e.g. checkpoints of one task); a path
            that is itself an item is kept as given (its loader says what is wrong with it).
        missing_ok: a path that is no folder is passed through (its loader reports it) instead of
            raising.
        option: prefix of the messages (e.g. ``"--data "``).

    Raises:
        ValueError: a path is no folder (``no such folder``), or a folder that is no item holds none.
    """
    out: list[Path] = []
    for p in map(Path, paths):
        if (p / marker).is_file():
            out.append(p)
            continue
        if not p.is_dir():
            if missing_ok:
                out.append(p)
                continue
            raise ValueError(f"{option}{p}: no such folder")
        subs = sorted(q for q in p.iterdir() if (q / marker).is_file() and (keep is None or keep(q)))
        if not subs:
            raise ValueError(f"{option}{p}: neither a {what} (no {marker}) nor a folder of them")
        out.extend(subs)
    return out
