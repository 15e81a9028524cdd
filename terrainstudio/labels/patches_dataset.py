"""The doc 004 hold-patch dataset of a session (``terrainstudio holds-dataset``) and its torch Dataset.

For every camera image of a session that has a hold mask — painted in the label store
(``source="painted"``) or the simulator's true holds (``source="truth"``) — the image is cut into
the 14 x 19 perspective-corrected patches of :mod:`terrainstudio.labels.patches`, labelled and
augmented x9. The result is a :class:`~terrainstudio.labels.patches.PatchSet`, written as ``.npz``
and read back by :class:`HoldPatchDataset` (a ``torch.utils.data.Dataset``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from .patches import PatchConfig, PatchSet, build_image_patches

__all__ = ["DatasetRequest", "session_hold_images", "build_session_dataset", "HoldPatchDataset"]


@dataclass(frozen=True)
class DatasetRequest:
    """What to build: ``source`` of the masks, optional ``camera`` filter, the patch config, a seed
    for the augmentation and the tilt (rad) to use for cameras that recorded none (None: refuse)."""

    source: Literal["painted", "truth"] = "painted"
    camera: str | None = None
    config: PatchConfig = PatchConfig()
    seed: int = 0
    default_tilt: float | None = None


def session_hold_images(reader, source: str, hold_store=None, session_id: str | None = None,
                        camera: str | None = None) -> list[tuple[str, int, np.ndarray]]:
    """The ``(camera, image index, class map)`` of every image with a mask of ``source``."""
    cams = list(reader.cameras)
    if camera is not None:
        if camera not in cams:
            raise ValueError(f"camera: expected one of the session's cameras {cams}, found {camera!r}")
        cams = [camera]
    out: list[tuple[str, int, np.ndarray]] = []
    if source == "truth":
        for cam in cams:
            for m in range(len(reader.camera_frames(cam))):
                t = reader.truth_holds(cam, m)
                if t is not None:
                    out.append((cam, m, np.asarray(t, dtype=np.uint8)))
    elif source == "painted":
        if hold_store is None or session_id is None:
            raise ValueError("hold_store: expected a HoldStore and a session id for source='painted', found none")
        for row in hold_store.painted_images(session_id):
            if row["camera"] in cams:
                mask, _ = hold_store.mask(session_id, row["camera"], row["image"])
                out.append((row["camera"], int(row["image"]), mask))
    else:
        raise ValueError(f"source: expected 'painted' or 'truth', found {source!r}")
    return out


def build_session_dataset(reader, request: DatasetRequest = DatasetRequest(), hold_store=None,
                          session_id: str | None = None) -> PatchSet:
    """Patches of every masked image of ``reader`` (a SessionReader). Raises ValueError when the
    session has no masked image, an image has no depth, or a camera recorded no tilt."""
    items = session_hold_images(reader, request.source, hold_store, session_id, request.camera)
    if not items:
        raise ValueError(
            f"session {getattr(reader, 'name', '?')!r}: expected at least one image with a {request.source} hold mask"
            + (f" on camera {request.camera!r}" if request.camera else "") + ", found none"
        )
    rng = np.random.default_rng(request.seed)
    sets = []
    tilts: dict[str, np.ndarray | None] = {}
    for cam, m, mask in items:
        if cam not in tilts:
            t = reader.camera_tilt(cam)
            tilts[cam] = None if t is None else np.asarray(t, dtype=np.float64)
        t = tilts[cam]
        if t is not None and m < len(t):
            tilt = float(t[m])
        elif request.default_tilt is not None:
            tilt = float(request.default_tilt)
        else:
            raise ValueError(f"camera {cam!r}: expected a recorded camera tilt for image {m} (or --tilt), found none")
        depth = reader.depth(cam, m)
        if depth is None:
            raise ValueError(f"camera {cam!r} image {m}: expected a depth image for the region proposal, found none")
        rgb = reader.image(cam, m)
        sets.append(build_image_patches(rgb, depth, mask, tilt, request.config, rng, source=f"{cam}/{m}"))
    return PatchSet.concatenate(sets)


def _torch_dataset_base():
    import torch.utils.data

    return torch.utils.data.Dataset


class HoldPatchDataset(_torch_dataset_base()):
    """``torch.utils.data.Dataset`` over a :class:`PatchSet` (or the ``.npz`` written by
    ``terrainstudio holds-dataset``).

    Item ``i``: ``{"image": (2, 60, 60) float32, "side": (3,) float32, "label": (2,) float32
    (p*_f, p*_h), "target": (4,) float32 (x_f, y_f, x_h, y_h)}`` — the inputs and targets of doc 004's
    multi-task loss (eq. 1).

    Example:
        >>> ds = HoldPatchDataset("holds.npz")            # doctest: +SKIP
        >>> loader = torch.utils.data.DataLoader(ds, batch_size=128, shuffle=True)  # doctest: +SKIP
    """

    def __init__(self, data: PatchSet | str | Path, drop_without_depth: bool = False):
        ps = data if isinstance(data, PatchSet) else PatchSet.load_npz(data)
        self.patches = ps
        self.index = np.nonzero(ps.depth_valid)[0] if drop_without_depth else np.arange(len(ps))

    def __len__(self) -> int:
        return int(self.index.size)

    def __getitem__(self, i: int) -> dict:
        import torch

        k = int(self.index[i])
        ps = self.patches
        return {
            "image": torch.from_numpy(np.ascontiguousarray(ps.images[k])),
            "side": torch.from_numpy(ps.side[k]),
            "label": torch.from_numpy(ps.labels[k].astype(np.float32)),
            "target": torch.from_numpy(ps.targets[k]),
        }
