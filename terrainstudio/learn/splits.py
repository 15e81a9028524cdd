"""Train / validation splits that do not leak: whole sessions, or time blocks with a guard gap.

Neighbouring keyframes of one run share most of their map (the robot moved a little between
them), so a random per-keyframe split would validate on near-copies of training samples.
``split_by_time_blocks`` cuts a run into blocks of consecutive keyframes, sends whole blocks to
validation and drops ``gap`` training keyframes on each side of every validation block, so no two
neighbouring keyframes lie on both sides of the split.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TypeVar

import numpy as np

__all__ = ["split_by_session", "split_by_time_blocks"]

S = TypeVar("S", str, Path)


def split_by_session(sessions: Sequence[S], val: Sequence[str | Path]) -> tuple[list[S], list[S]]:
    """``(train, val)``: the sessions named in ``val`` (by folder name or path) and the rest.

    Order is kept. ``ValueError`` on duplicate sessions, a ``val`` entry that names none of them,
    or a split that leaves no training session.
    """
    sessions = list(sessions)
    names = [Path(s).name for s in sessions]
    resolved = [str(Path(s).resolve()) for s in sessions]
    if len(set(resolved)) != len(resolved):
        raise ValueError(f"sessions listed twice: {sorted({r for r in resolved if resolved.count(r) > 1})}")
    chosen: set[int] = set()
    for v in val:
        rv = str(Path(v).resolve())
        hits = [i for i, s in enumerate(sessions) if str(v) in (str(s), names[i]) or rv == resolved[i]]
        if not hits:
            raise ValueError(f"validation session {str(v)!r} is not among the sessions ({', '.join(names)})")
        chosen.update(hits)
    train = [s for i, s in enumerate(sessions) if i not in chosen]
    if not train:
        raise ValueError("the split leaves no training session")
    return train, [s for i, s in enumerate(sessions) if i in chosen]


def split_by_time_blocks(
    times: Sequence[float] | np.ndarray,
    val_fraction: float = 0.2,
    block_len: int = 8,
    gap: int = 1,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """``(train, val)`` positions into ``times`` (keyframe times or indices of one run).

    The keyframes, in time order, are cut into blocks of ``block_len``; ``round(val_fraction *
    n_blocks)`` blocks (at least one, never all, when ``val_fraction`` > 0) chosen with ``seed``
    go to validation; every training keyframe within ``gap`` places (in time order) of a
    validation keyframe is dropped. So any training and validation keyframe have at least
    ``gap`` keyframes between them. Both arrays are sorted ascending (int64). Deterministic.
    """
    t = np.asarray(times)
    if t.ndim != 1:
        raise ValueError(f"times must be one-dimensional, got shape {t.shape}")
    n = len(t)
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    if block_len < 1 or gap < 0:
        raise ValueError(f"block_len must be >= 1 and gap >= 0 (got {block_len}, {gap})")
    if n and np.issubdtype(t.dtype, np.floating) and not np.isfinite(t).all():
        raise ValueError("times must be finite")
    order = np.argsort(t, kind="stable")
    if val_fraction == 0.0 or n == 0:
        return np.sort(order).astype(np.int64), np.zeros(0, dtype=np.int64)
    n_blocks = math.ceil(n / block_len)
    if n_blocks < 2:
        raise ValueError(f"{n} keyframes make {n_blocks} block(s) of {block_len}: too few to split")
    n_val = min(max(round(val_fraction * n_blocks), 1), n_blocks - 1)
    rng = np.random.default_rng(seed)
    val_blocks = rng.choice(n_blocks, size=n_val, replace=False)
    is_val = np.zeros(n, dtype=bool)
    for b in val_blocks:
        is_val[b * block_len : (b + 1) * block_len] = True
    # distance (in time order) from each place to the nearest validation place
    pos = np.arange(n)
    val_pos = pos[is_val]
    nearest = np.searchsorted(val_pos, pos)
    left = np.abs(pos - val_pos[np.clip(nearest - 1, 0, len(val_pos) - 1)])
    right = np.abs(val_pos[np.clip(nearest, 0, len(val_pos) - 1)] - pos)
    dist = np.minimum(left, right)
    keep_train = ~is_val & (dist > gap)
    if not keep_train.any():
        raise ValueError(
            f"the split leaves no training keyframe ({n} keyframes, block_len {block_len}, gap {gap})"
        )
    return np.sort(order[keep_train]).astype(np.int64), np.sort(order[is_val]).astype(np.int64)
