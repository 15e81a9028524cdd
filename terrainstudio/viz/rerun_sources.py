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
            camera's frames): terrain labels propagated into the images, or None.
        hold_mask: ``(camera, m) -> (h, w) uint8 | None`` painted holds (0 none, 1 foot, 2 hand,
            3 both), or None.
        map_mask: ``keyframe position -> (H, W) uint8 class map | None``, or None.
        footholds: ``(centers (F, 3) world, class_ids (F,))`` of the labelled footholds / track
            contacts (``derived/labels/footholds.npz`` of ``labels.propagate``), or None.
    """

    classes: list[TerrainClass]
    transitions: list[tuple[int, int]] = field(default_factory=list)
    image_mask: Callable[[str, int], np.ndarray | None] | None = None
    hold_mask: Callable[[str, int], np.ndarray | None] | None = None
    map_mask: Callable[[int], np.ndarray | None] | None = None
    footholds: tuple[np.ndarray, np.ndarray] | None = None

    def class_by_id(self) -> dict[int, TerrainClass]:
        return {c.id: c for c in self.classes}


@dataclass
class Predictions:
    """Cached inference results of one session (from ``<session>/derived/infer``).

    Attributes:
        method: ``"<pose method> / <map method>"`` names of the results used.
        roll, pitch, z: ``(N,)`` predicted pose per frame (z in the world frame), NaN where not
            predicted; None when no pose method has results.
        xy: ``(N, 2)`` predicted positions or None (pose methods predict roll, pitch and z at the
            recorded x, y).
        support: ``keyframe position -> Heightmap | None`` (None where not computed), or None
            when no map method has results.
        n_support: number of keyframes with a predicted map.
    """

    method: str
    roll: np.ndarray | None = None
    pitch: np.ndarray | None = None
    z: np.ndarray | None = None
    xy: np.ndarray | None = None
    support: Callable[[int], object | None] | None = None
    n_support: int = 0


def _class_color(raw, class_id: int) -> tuple[int, int, int]:
    if raw is None:
        return default_class_color(class_id)
    if isinstance(raw, str):
        return hex_to_rgb(raw)
    vals = tuple(int(v) for v in raw)[:3]
    if len(vals) != 3:
        raise ValueError(f"color of class {class_id}: expected '#rrggbb' or (r, g, b), found {raw!r}")
    return vals  # type: ignore[return-value]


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


def _mask_reader(folders: list[Path]):
    """``(camera, m) -> mask | None`` reading ``<folder>/masks/<camera>/<m:06d>.png`` (the layout
    ``terrainstudio.labels.propagate`` writes) from the first folder that has it."""
    import cv2

    def read(camera: str, m: int):
        for f in folders:
            p = f / "masks" / camera / f"{int(m):06d}.png"
            if p.is_file():
                a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
                if a is None:
                    raise ValueError(f"{p}: expected a readable PNG class mask, found an unreadable file")
                return a if a.ndim == 2 else a[..., 0]
        return None

    return read


def load_labels(label_store, session_id: str, reader=None) -> LabelData | None:
    """Labels of ``session_id``: vocabulary and transitions from the ``LabelStore`` (an instance
    or a ``labels.sqlite`` path), painted hold masks from its hold tables (schema >= 2), and label
    masks propagated into the images when ``<session>/derived`` holds them
    (``derived/**/masks/<camera>/<m:06d>.png``). None without a store.
    """
    if label_store is None:
        return None
    from terrainstudio.labels.store import LabelStore

    if isinstance(label_store, (str, Path)):
        path = Path(label_store)
        if not path.is_file():
            return None
        label_store = LabelStore(path)
    classes = [TerrainClass(int(c.id), str(c.name), _class_color(c.color, int(c.id))) for c in label_store.classes()]
    if not classes:
        return None
    transitions = sorted((int(t.frame), int(t.class_id)) for t in label_store.transitions(session_id))
    data = LabelData(classes, transitions)
    try:
        from terrainstudio.labels.holds_store import HoldStore

        holds = HoldStore(label_store)
        painted = {(r["camera"], int(r["image"])) for r in holds.painted_images(session_id)}
        if painted:
            data.hold_mask = lambda cam, m: holds.mask(session_id, cam, int(m))[0] if (cam, int(m)) in painted else None
    except (ImportError, ValueError):  # no hold tables in this store
        pass
    if reader is not None and getattr(reader, "path", None) is not None:
        derived = Path(reader.path) / "derived"
        folders = sorted({p.parent.parent.parent for p in derived.glob("**/masks/*/*.png")}) if derived.is_dir() else []
        if folders:
            data.image_mask = _mask_reader(folders)
        fh = derived / "labels" / "footholds.npz"
        if fh.is_file():
            with np.load(fh, allow_pickle=False) as z:
                centers = np.asarray(z["center"], np.float64)
                cls = np.asarray(z["class_id"]).astype(np.int64)
            if centers.ndim != 2 or centers.shape[1] != 3 or len(cls) != len(centers):
                raise ValueError(f"{fh}: expected center (F, 3) and class_id (F,), found {centers.shape} and {cls.shape}")
            data.footholds = (centers, cls)
    return data


def _cached_results(derived: Path) -> list[tuple[float, str, Path, dict]]:
    """``(updated_at, kind, folder, meta)`` of every cached result under ``derived/infer``."""
    import json

    out = []
    root = derived / "infer"
    if not root.is_dir():
        return out
    for meta_path in root.glob("*/v*/*/meta.json"):
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError):
            continue
        if not (meta_path.parent / "done.npy").is_file():
            continue
        out.append((float(meta.get("updated_at", 0.0)), str(meta.get("kind", "")), meta_path.parent, meta))
    out.sort(key=lambda r: r[0])
    return out


def load_predictions(reader, pose_method: str | None = None, map_method: str | None = None) -> Predictions | None:
    """Cached predictions of a session from ``<session>/derived/infer/<method>/v<version>/<params>/``
    (the layout of ``terrainstudio.infer.cache``): the most recently updated pose result and map
    result (or those of the named methods). None when nothing is cached.
    """
    root = getattr(reader, "path", None)
    if root is None:
        return None
    derived = Path(root) / "derived"
    results = _cached_results(derived)
    if not results:
        return None

    def pick(kind: str, name: str | None):
        rows = [r for r in results if r[1] == kind and (name is None or r[3].get("method") == name)]
        if name is not None and not rows:
            have = sorted({r[3].get("method") for r in results if r[1] == kind})
            raise ValueError(f"{kind}_method: expected one of the cached {kind} methods {have}, found {name!r}")
        return rows[-1] if rows else None

    pose = pick("pose", pose_method)
    maps = pick("map", map_method)
    if pose is None and maps is None:
        return None
    names = []
    pred = Predictions(method="")
    N = int(reader.n_frames)
    if pose is not None:
        d = pose[2]
        done = np.load(d / "done.npy", allow_pickle=False).astype(bool)
        if len(done) != N:
            raise ValueError(f"{d / 'done.npy'}: expected {N} frames, found {len(done)}")
        vals = {}
        for k, fname in (("roll", "roll"), ("pitch", "pitch"), ("z", "z_world")):
            a = np.load(d / f"{fname}.npy", allow_pickle=False).astype(np.float64)
            vals[k] = np.where(done, a, np.nan)
        pred.roll, pred.pitch, pred.z = vals["roll"], vals["pitch"], vals["z"]
        names.append(f"{pose[3].get('method')} v{pose[3].get('version')}")
    if maps is not None:
        d = maps[2]
        stack = np.load(d / "maps.npy", mmap_mode="r", allow_pickle=False)
        done = np.load(d / "done.npy", allow_pickle=False).astype(bool)
        grid = getattr(reader, "keyframe_grid", None) or {}
        from terrainstudio.core.heightmap import Heightmap

        def support(kf: int, stack=stack, done=done, grid=grid):
            if not (0 <= kf < len(done)) or not done[kf]:
                return None
            return Heightmap({"elevation": np.array(stack[kf], np.float32)}, float(grid.get("resolution", 0.1)),
                             tuple(grid.get("center", (0.0, 0.0))), str(grid.get("frame", "base_link")))

        pred.support = support
        pred.n_support = int(done.sum())
        names.append(f"{maps[3].get('method')} v{maps[3].get('version')}")
    pred.method = " / ".join(names)
    return pred
