"""Terrain transitions -> per-frame classes and intervals (doc 001 sec. II-B1).

A transition ``(frame, t_ns, class_id)`` means "from this frame on, the terrain is ``class_id``";
the label holds until the next transition, the last one until the end of the run. Frames before
the first transition are unlabelled (class 0); after it there are no gaps.

Example:
    >>> import numpy as np
    >>> from terrainstudio.labels.store import Transition
    >>> frame_classes([Transition(2, 20, 1), Transition(5, 50, 3)], 7)
    array([0, 0, 1, 1, 1, 3, 3], dtype=uint8)
    >>> [(t.frame, t.class_id) for t in transitions_from_frame_classes(np.array([0, 0, 1, 1, 3, 3]), np.arange(6))]
    [(2, 1), (4, 3)]
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .store import LabelError, Transition

__all__ = ["Interval", "frame_classes", "intervals", "transitions_from_frame_classes", "frames_at_times"]


@dataclass(frozen=True)
class Interval:
    """Frames ``frame_start .. frame_end`` (inclusive) / times ``[t_start, t_end)`` of one class.

    ``t_end`` is the timestamp of the next transition; for the last interval it is the last
    timestamp of the run plus one nanosecond (so the last frame is inside).
    """

    t_start: int
    t_end: int
    class_id: int
    frame_start: int
    frame_end: int


def _arrays(transitions: Sequence[Transition]) -> tuple[np.ndarray, np.ndarray]:
    tr = sorted(transitions, key=lambda t: t.frame)
    frames = np.array([t.frame for t in tr], np.int64)
    classes = np.array([t.class_id for t in tr], np.int64)
    if frames.size and (np.any(np.diff(frames) <= 0) or frames[0] < 0):
        raise LabelError(f"transitions: expected distinct frames >= 0, found {frames.tolist()}")
    return frames, classes


def frame_classes(transitions: Sequence[Transition], n_frames: int) -> np.ndarray:
    """The class of every frame.

    Args:
        transitions: any order; frames must be distinct.
        n_frames: N, the number of frames of the run.

    Returns:
        ``(N,) uint8``: 0 before the first transition, else the class of the latest transition at or
        before the frame. Transitions at frames >= N are ignored.
    """
    if int(n_frames) < 0:
        raise LabelError(f"n_frames: expected >= 0, found {n_frames}")
    frames, classes = _arrays(transitions)
    out = np.zeros(int(n_frames), np.uint8)
    if frames.size == 0:
        return out
    idx = np.searchsorted(frames, np.arange(int(n_frames)), side="right") - 1
    has = idx >= 0
    out[has] = classes[idx[has]]
    return out


def intervals(transitions: Sequence[Transition], timestamps: np.ndarray) -> list[Interval]:
    """The class intervals of a run.

    Args:
        transitions: transitions (frames index ``timestamps``).
        timestamps: ``(N,) int64`` ns of the run's frames.
    """
    ts = np.asarray(timestamps, np.int64)
    frames, classes = _arrays(transitions)
    keep = frames < ts.size
    frames, classes = frames[keep], classes[keep]
    out: list[Interval] = []
    for k in range(frames.size):
        f0 = int(frames[k])
        f1 = int(frames[k + 1]) - 1 if k + 1 < frames.size else ts.size - 1
        t1 = int(ts[frames[k + 1]]) if k + 1 < frames.size else int(ts[-1]) + 1
        out.append(Interval(int(ts[f0]), t1, int(classes[k]), f0, f1))
    return out


def frames_at_times(t_ns: np.ndarray, timestamps: np.ndarray) -> np.ndarray:
    """The first frame whose timestamp is >= each time (a transition at ``t`` starts there).

    Args:
        t_ns: ``(M,)`` int64 times.
        timestamps: ``(N,)`` strictly increasing int64 ns.

    Returns:
        ``(M,) int64`` frame indices; raises ``LabelError`` for a time after the last frame.
    """
    ts = np.asarray(timestamps, np.int64)
    t = np.asarray(t_ns, np.int64)
    idx = np.searchsorted(ts, t, side="left")
    bad = idx >= ts.size
    if np.any(bad):
        raise LabelError(
            f"t_start: expected times <= the last timestamp {int(ts[-1]) if ts.size else None}, "
            f"found {t[bad][:5].tolist()}"
        )
    return idx.astype(np.int64)


def transitions_from_frame_classes(classes: np.ndarray, timestamps: np.ndarray) -> list[Transition]:
    """The minimal transitions that reproduce a per-frame class array (0 = unlabelled is only
    allowed before the first labelled frame: transitions leave no gaps).

    Args:
        classes: ``(N,)`` int class per frame.
        timestamps: ``(N,)`` int64 ns.
    """
    c = np.asarray(classes, np.int64)
    ts = np.asarray(timestamps, np.int64)
    if c.shape != ts.shape:
        raise LabelError(f"classes: expected shape {ts.shape} like timestamps, found {c.shape}")
    labelled = np.flatnonzero(c > 0)
    if labelled.size == 0:
        return []
    first = int(labelled[0])
    if np.any(c[first:] <= 0):
        raise LabelError(f"classes: expected no unlabelled frames after frame {first}, found some")
    change = np.flatnonzero(np.diff(c[first:]) != 0) + first + 1
    frames = np.concatenate([[first], change])
    return [Transition(int(f), int(ts[f]), int(c[f])) for f in frames]
