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

__all__ = [
    "TerrainClass",
    "LabelData",
    "MapPrediction",
    "PosePrediction",
    "Predictions",
    "load_labels",
    "load_predictions",
    "name_list",
    "pose_source",
    "truth_classes",
]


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
class MapPrediction:
    """The cached keyframe maps of one map method (its newest result).

    Attributes:
        method, version: the method's name and version (``meta.json``).
        support: ``keyframe position -> Heightmap | None`` (None where not computed).
        n_support: number of keyframes with a predicted map.
        updated_at: ``meta.json`` ``updated_at`` (seconds since the epoch).
    """

    method: str
    version: str
    support: Callable[[int], object | None]
    n_support: int = 0
    updated_at: float = 0.0


@dataclass
class PosePrediction:
    """The cached per-frame poses of one pose source (the newest result of a pose method on one map).

    Attributes:
        source: what the recording calls it: the map the ``pose`` method was solved on (``li``,
            ``ground_truth``, ``input``, ``truth_support`` or a map method's name); the method's
            name for another pose method (``<method>-<map>`` when it has a ``map`` parameter too).
        method, version, map: the pose method, its version and its ``map`` parameter (or None).
        roll, pitch, z: ``(N,)`` predicted pose per frame (z in the world frame), NaN where not
            predicted.
        xy: ``(N, 2)`` predicted positions or None (pose methods predict roll, pitch and z at the
            recorded x, y).
        updated_at: ``meta.json`` ``updated_at``.
    """

    source: str
    method: str
    version: str
    roll: np.ndarray
    pitch: np.ndarray
    z: np.ndarray
    map: str | None = None
    xy: np.ndarray | None = None
    updated_at: float = 0.0


@dataclass
class Predictions:
    """Cached inference results of one session (from ``<session>/derived/infer``): every map method
    and every pose source, each with its newest result, oldest first."""

    maps: list[MapPrediction] = field(default_factory=list)
    poses: list[PosePrediction] = field(default_factory=list)

    @property
    def method(self) -> str:
        """One line naming the results used, e.g. ``"pose(li) v1, pose(tiny) v1 / li v1, tiny v3"``."""
        poses = ", ".join(f"{p.method}({p.map}) v{p.version}" if p.map else f"{p.method} v{p.version}" for p in self.poses)
        maps = ", ".join(f"{m.method} v{m.version}" for m in self.maps)
        return " / ".join(x for x in (poses, maps) if x)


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
        data.map_mask = _map_mask_reader(reader)
        fh = derived / "labels" / "footholds.npz"
        if fh.is_file():
            with np.load(fh, allow_pickle=False) as z:
                centers = np.asarray(z["center"], np.float64)
                cls = np.asarray(z["class_id"]).astype(np.int64)
            if centers.ndim != 2 or centers.shape[1] != 3 or len(cls) != len(centers):
                raise ValueError(f"{fh}: expected center (F, 3) and class_id (F,), found {centers.shape} and {cls.shape}")
            data.footholds = (centers, cls)
    return data


def _map_mask_reader(reader) -> Callable[[int], np.ndarray | None] | None:
    """``kf -> (H, W) uint8`` the propagated world label map (``derived/labels/label_map.npz`` of
    ``labels.propagate``) on keyframe ``kf``'s robot-centric grid: each cell's class is that of the
    label-map cell under its centre in the world (the keyframe's base_link x, y and yaw; maps are
    yaw- and gravity-aligned), 0 = unlabelled or outside. None before any propagation."""
    from terrainstudio.core import Heightmap
    from terrainstudio.viz.scene_labels import load_label_overlay

    ov = load_label_overlay(reader.path)
    grid = getattr(reader, "keyframe_grid", None)
    kfi = np.asarray(reader.keyframe_indices)
    if ov is None or not grid or not len(kfi):
        return None
    BX, BY = Heightmap.zeros(tuple(grid["shape"]), float(grid["resolution"]), tuple(grid["center"]), grid["frame"]).cell_centers()
    poses = reader.poses
    world_frame = grid["frame"] == "map"

    def mask(kf: int) -> np.ndarray:
        if world_frame:
            xy = np.stack([BX, BY], -1)
        else:
            p = np.asarray(poses[int(kfi[int(kf)])], float)
            c, s_ = np.cos(p[5]), np.sin(p[5])
            xy = np.stack([p[0] + c * BX - s_ * BY, p[1] + s_ * BX + c * BY], -1)
        return ov.class_at(xy)

    return mask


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


def name_list(value) -> tuple[str, ...] | None:
    """A method filter as a tuple of names: None stays None; ``"a,b"`` or ``["a", "b,c"]`` are split
    at commas (blanks dropped); an empty result is None (no filter)."""
    if value is None:
        return None
    items = [value] if isinstance(value, str) else list(value)
    names = tuple(n.strip() for item in items for n in str(item).split(",") if n.strip())
    return names or None


def _newest(rows: list[tuple[float, str, Path, dict]], key: Callable[[dict], str]) -> dict[str, tuple[float, str, Path, dict]]:
    """The newest row (largest ``updated_at``) per ``key(meta)``, in the order of those rows."""
    out: dict[str, tuple[float, str, Path, dict]] = {}
    for r in rows:  # sorted by updated_at: later rows replace earlier ones
        out.pop(key(r[3]), None)
        out[key(r[3])] = r
    return out


def pose_source(meta: dict) -> str:
    """The name a pose result has in a recording: the ``map`` it was solved on for the ``pose``
    method, the method's name otherwise (``<method>-<map>`` when it has a ``map`` parameter)."""
    method = str(meta.get("method"))
    m = (meta.get("params") or {}).get("map")
    if m is None:
        return method
    return str(m) if method == "pose" else f"{method}-{m}"


def _pick(newest: dict, names: tuple[str, ...] | None, kind: str, aliases: Callable[[dict], set[str]]) -> list:
    if names is None:
        return list(newest.values())
    have = sorted(set().union(*(aliases(r[3]) for r in newest.values())))
    unknown = [n for n in names if not any(n in aliases(r[3]) for r in newest.values())]
    if unknown:
        raise ValueError(f"{kind}_method: expected names of cached {kind} results {have}, found {unknown}")
    return [r for r in newest.values() if aliases(r[3]) & set(names)]


def _load_pose(reader, row) -> PosePrediction:
    updated, _, d, meta = row
    N = int(reader.n_frames)
    done = np.load(d / "done.npy", allow_pickle=False).astype(bool)
    if len(done) != N:
        raise ValueError(f"{d / 'done.npy'}: expected {N} frames, found {len(done)}")
    vals = {}
    for k, fname in (("roll", "roll"), ("pitch", "pitch"), ("z", "z_world")):
        a = np.load(d / f"{fname}.npy", allow_pickle=False).astype(np.float64)
        vals[k] = np.where(done, a, np.nan)
    m = (meta.get("params") or {}).get("map")
    return PosePrediction(pose_source(meta), str(meta.get("method")), str(meta.get("version")), vals["roll"], vals["pitch"], vals["z"],
                          map=None if m is None else str(m), updated_at=updated)


def _load_maps(reader, row) -> MapPrediction:
    updated, _, d, meta = row
    stack = np.load(d / "maps.npy", mmap_mode="r", allow_pickle=False)
    done = np.load(d / "done.npy", allow_pickle=False).astype(bool)
    grid = getattr(reader, "keyframe_grid", None) or {}
    from terrainstudio.core.heightmap import Heightmap

    def support(kf: int):
        if not (0 <= kf < len(done)) or not done[kf]:
            return None
        return Heightmap({"elevation": np.array(stack[kf], np.float32)}, float(grid.get("resolution", 0.1)),
                         tuple(grid.get("center", (0.0, 0.0))), str(grid.get("frame", "base_link")))

    return MapPrediction(str(meta.get("method")), str(meta.get("version")), support, int(done.sum()), updated)


def load_predictions(reader, pose_method=None, map_method=None) -> Predictions | None:
    """Cached predictions of a session from ``<session>/derived/infer/<method>/v<version>/<params>/``
    (the layout of ``terrainstudio.infer.cache``): every map method and every pose source (one per
    pose method and ``map`` parameter), each with its most recently updated result (``meta.json``
    ``updated_at``; older versions and parameters are ignored).

    Args:
        reader: the session.
        pose_method: None (all) or names (a list, or a comma-separated string): a pose method's
            name (all its sources) or a pose source (``li``, a model name, ...).
        map_method: None (all) or map method names.

    Returns:
        :class:`Predictions` (oldest first), or None when nothing is cached or selected. A name
        that matches no cached result raises ValueError naming the cached ones.
    """
    root = getattr(reader, "path", None)
    if root is None:
        return None
    results = _cached_results(Path(root) / "derived")
    if not results:
        return None
    poses = _newest([r for r in results if r[1] == "pose"], pose_source)
    maps = _newest([r for r in results if r[1] == "map"], lambda m: str(m.get("method")))
    pose_rows = _pick(poses, name_list(pose_method), "pose", lambda m: {pose_source(m), str(m.get("method"))})
    map_rows = _pick(maps, name_list(map_method), "map", lambda m: {str(m.get("method"))})
    if not pose_rows and not map_rows:
        return None
    return Predictions(maps=[_load_maps(reader, r) for r in map_rows], poses=[_load_pose(reader, r) for r in pose_rows])
