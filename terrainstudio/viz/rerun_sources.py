"""What a rerun recording takes from outside the session: terrain labels and cached predictions.

Both are optional: a recording of a session without labels or predictions is complete without
them. These adapters are the only place that knows the label store and the ``derived/`` cache, so
the logger itself only sees the small typed records below.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .rerun_colormap import default_class_color, hex_to_rgb

__all__ = ["TerrainClass", "LabelData", "Predictions", "load_labels", "load_predictions", "truth_classes"]


@dataclass
class TerrainClass:
    """One class of a label vocabulary: ``id`` 1..255 (0 = unlabelled), name and RGB colour."""

    id: int
    name: str
    color: tuple[int, int, int]


@dataclass
class LabelData:
    """Labels of one session.

    Attributes:
        classes: the vocabulary (ids as used in ``transitions`` and masks).
        transitions: ``(frame, class_id)`` sorted by frame: "from this frame on, the class is ...".
        image_mask: ``(camera, m) -> (h, w) uint8 class map | None`` (m = index into the
            camera's frames), or None when no image masks exist.
        map_mask: ``keyframe index -> (H, W) uint8 class map | None`` for the keyframe's
            robot-centric map, or None.
    """

    classes: list[TerrainClass]
    transitions: list[tuple[int, int]] = field(default_factory=list)
    image_mask: Callable[[str, int], np.ndarray | None] | None = None
    map_mask: Callable[[int], np.ndarray | None] | None = None

    def class_by_id(self) -> dict[int, TerrainClass]:
        return {c.id: c for c in self.classes}


@dataclass
class Predictions:
    """Cached inference results of one session (from ``<session>/derived``).

    Attributes:
        method: the method / model name that produced them.
        roll, pitch, z: ``(N,)`` predicted pose components per frame, NaN where not predicted.
        xy: ``(N, 2)`` predicted positions or None (a predicted trajectory).
        support: ``keyframe index -> Heightmap | None`` predicted support heightmaps, or None.
    """

    method: str
    roll: np.ndarray | None = None
    pitch: np.ndarray | None = None
    z: np.ndarray | None = None
    xy: np.ndarray | None = None
    support: Callable[[int], object | None] | None = None


def _class_color(raw, class_id: int) -> tuple[int, int, int]:
    if raw is None:
        return default_class_color(class_id)
    if isinstance(raw, str):
        return hex_to_rgb(raw)
    vals = tuple(int(v) for v in raw)[:3]
    if len(vals) != 3:
        raise ValueError(f"color of class {class_id}: expected '#rrggbb' or (r, g, b), found {raw!r}")
    return vals  # type: ignore[return-value]


def _get(obj, name, default=None):
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


def truth_classes(reader) -> list[TerrainClass]:
    """The simulator's ground-truth class vocabulary of a session: ids are positions in
    ``reader.truth_class_names`` (0 = unknown is left out); colours are the simulator materials'
    colours where the names match, else a stable palette. Empty when the session has none."""
    names = list(getattr(reader, "truth_class_names", None) or [])
    try:
        from terrainstudio.sessions.simulate.materials import MATERIALS

        colors = {m.name: tuple(int(c) for c in m.color) for m in MATERIALS}
    except ImportError:
        colors = {}
    return [TerrainClass(i, str(nm), colors.get(str(nm), default_class_color(i))) for i, nm in enumerate(names) if i > 0]


def load_labels(label_store, session_id: str, n_frames: int | None = None) -> LabelData | None:
    """Labels of ``session_id`` from the labels engineer's ``LabelStore`` (or a db path).

    Returns None when there is no store or it has no vocabulary. Each part (transitions, image
    masks, map masks) is taken only when the store provides it.
    """
    if label_store is None:
        return None
    if isinstance(label_store, (str, Path)):
        path = Path(label_store)
        if not path.exists():
            return None
        from terrainstudio.labels.store import LabelStore  # the labels engineer's store

        label_store = LabelStore(path)

    classes: list[TerrainClass] = []
    for c in _call_first(label_store, ["classes", "terrain_classes", "list_classes"]) or []:
        cid = int(_get(c, "id"))
        classes.append(TerrainClass(cid, str(_get(c, "name", cid)), _class_color(_get(c, "color"), cid)))
    if not classes:
        return None

    transitions: list[tuple[int, int]] = []
    for t in _call_first(label_store, ["transitions", "get_transitions", "list_transitions"], session_id) or []:
        transitions.append((int(_get(t, "frame")), int(_get(t, "class_id"))))
    transitions.sort()

    image_mask = None
    for name in ("image_label_mask", "label_mask", "image_mask"):
        fn = getattr(label_store, name, None)
        if callable(fn):
            image_mask = lambda cam, m, fn=fn: fn(session_id, cam, m)  # noqa: E731
            break
    map_mask = None
    for name in ("map_label_mask", "keyframe_label_mask"):
        fn = getattr(label_store, name, None)
        if callable(fn):
            map_mask = lambda kf, fn=fn: fn(session_id, kf)  # noqa: E731
            break
    return LabelData(classes, transitions, image_mask, map_mask)


def _call_first(obj, names, *args):
    for name in names:
        fn = getattr(obj, name, None)
        if callable(fn):
            return fn(*args)
    return None


def load_predictions(reader) -> Predictions | None:
    """Cached predictions of a session from ``<session>/derived`` (written by ``terrainstudio.infer``).

    Returns None when nothing is cached.
    """
    try:
        from terrainstudio.infer import cache as infer_cache  # the web engineer's cache, when it exists
    except ImportError:
        infer_cache = None
    if infer_cache is not None and hasattr(infer_cache, "load_for_rerun"):
        return infer_cache.load_for_rerun(reader)
    return None
