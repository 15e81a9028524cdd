"""Hold-patch data for training and evaluation, built on the doc 004 patch dataset
(:mod:`terrainstudio.labels.patches_dataset`).

:func:`load_hold_images` cuts every masked image of the given sessions into its 266 unaugmented
patches (``PatchConfig(n_variants=1)``: variant 0, exactly what ``holds-dataset`` writes first) and
keeps, per patch, the image it came from and that image's terrain (the simulated world's name, else
the session's name). :class:`HoldTrainDataset` serves them with the x9 augmentation of
``docs/HOLDS.md`` drawn on the fly (item ``i`` is patch ``i // 9`` in variant ``i % 9``: 0 as is,
1 mirrored, 2-8 a random contrast / brightness of the intensity, odd ones mirrored; mirroring maps
the targets' x to 1 - x), so nine copies of every patch never sit in memory. Patches without depth
(the window of their vertex saw nothing: sky) are left out of training and evaluation.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from terrainstudio.labels.patches import PatchConfig
from terrainstudio.labels.patches_dataset import DatasetRequest, build_session_dataset

__all__ = ["HoldImages", "load_hold_images", "HoldTrainDataset", "session_terrain"]


def session_terrain(reader) -> str:
    """Terrain name of a session: the simulated world's name, else the session's name."""
    sim = reader.manifest.get("simulator") or {}
    return str(sim.get("world") or reader.name)


@dataclass
class HoldImages:
    """Unaugmented patches of a set of images.

    images: (N, 2, P, P) float16 (intensity, depth); side: (N, 3) float32; labels: (N, 2) uint8;
    targets: (N, 4) float32; sizes: (N,) int32 patch sides (px); tilt: (N,) float32; image: (N,)
    int32 index into ``info`` (``{"session", "path", "terrain", "camera", "m"}`` per image).
    """

    images: np.ndarray
    side: np.ndarray
    labels: np.ndarray
    targets: np.ndarray
    sizes: np.ndarray
    tilt: np.ndarray
    image: np.ndarray
    info: list[dict] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    def subset(self, keep: np.ndarray) -> HoldImages:
        keep = np.asarray(keep)
        kw = {f.name: getattr(self, f.name)[keep] for f in dataclasses.fields(self) if f.name != "info"}
        return HoldImages(**kw, info=self.info)

    def positive_rate(self) -> list[float]:
        return [float(self.labels[:, k].mean()) if len(self) else 0.0 for k in range(2)]


def load_hold_images(sessions, source: str = "truth", hold_store=None, camera: str | None = None,
                     default_tilt: float | None = None, config: PatchConfig | None = None,
                     images: dict | None = None) -> HoldImages:
    """Patches (with depth) of every masked image of ``sessions`` (session folders).

    ``source``: ``"truth"`` (simulated hold masks) or ``"painted"`` (the label store ``hold_store``,
    session ids = folder names); ``images``: optional ``{session name: set of image indices}`` to keep.
    """
    from terrainstudio.sessions import SessionReader

    cfg = dataclasses.replace(config or PatchConfig(), n_variants=1)
    parts, info = [], []
    for p in sessions:
        reader = SessionReader(p, validate=False)
        ps = build_session_dataset(reader, DatasetRequest(source=source, camera=camera, config=cfg,
                                                          default_tilt=default_tilt),
                                   hold_store=hold_store, session_id=Path(p).name)
        terrain = session_terrain(reader)
        keep = ps.depth_valid.copy()
        if images is not None:
            want = images.get(reader.name, images.get(Path(p).name, set()))
            src_ok = np.array([int(s.split("/")[1]) in want for s in ps.sources])
            keep &= src_ok[ps.image_index]
        base = len(info)
        for s in ps.sources:
            cam, m = s.split("/")
            info.append({"session": reader.name, "path": str(p), "terrain": terrain, "camera": cam, "m": int(m)})
        parts.append(dict(images=ps.images[keep].astype(np.float16), side=ps.side[keep], labels=ps.labels[keep],
                          targets=ps.targets[keep], sizes=ps.sizes[keep], tilt=ps.tilt[keep],
                          image=(ps.image_index[keep] + base).astype(np.int32)))
    if not parts:
        raise ValueError("sessions: expected at least one session, found none")
    return HoldImages(**{k: np.concatenate([q[k] for q in parts]) for k in parts[0]}, info=info)


def _torch_dataset_base():
    import torch.utils.data

    return torch.utils.data.Dataset


class HoldTrainDataset(_torch_dataset_base()):
    """x9-augmented view of :class:`HoldImages` (``variants=1``: the patches as they are).

    Item: ``{"image": (2, P, P) float32, "side": (3,), "label": (2,) float32, "target": (4,)}``.
    The jitter of item ``i`` in epoch ``e`` is drawn from ``default_rng([seed, e, i])``; with
    ``epoch_size`` an epoch is that many items drawn without replacement (so validation and
    checkpoint selection happen more often than once per 9 x N items).
    """

    def __init__(self, data: HoldImages, variants: int = 9, seed: int = 0, config: PatchConfig | None = None,
                 epoch_size: int | None = None):
        self.data = data
        self.variants = int(variants)
        self.seed = int(seed)
        self.cfg = config or PatchConfig()
        self.epoch_size = None if not epoch_size else min(int(epoch_size), len(data) * self.variants)
        self.set_epoch(0)

    def set_epoch(self, epoch: int) -> None:
        """``epoch_size``: each epoch is a fresh random draw of that many of the augmented items."""
        self.epoch = int(epoch)
        n = len(self.data) * self.variants
        self._items = (np.random.default_rng([self.seed, 7, self.epoch]).permutation(n)[:self.epoch_size]
                       if self.epoch_size else None)

    def __len__(self) -> int:
        return len(self.data) * self.variants if self.epoch_size is None else self.epoch_size

    def __getitem__(self, i: int) -> dict:
        import torch

        if self._items is not None:
            i = int(self._items[i])
        k, v = divmod(int(i), self.variants)
        d = self.data
        img = d.images[k].astype(np.float32)
        t = d.targets[k].copy()
        if v % 2 == 1:
            img = img[:, :, ::-1].copy()
            t[0], t[2] = 1.0 - t[0], 1.0 - t[2]
        if v >= 2:
            rng = np.random.default_rng([self.seed, self.epoch, int(i)])
            c = rng.uniform(*self.cfg.contrast_range)
            b = rng.uniform(*self.cfg.brightness_range)
            img[0] = np.clip(c * img[0] + b, -1.0, 1.0)
        return {"image": torch.from_numpy(img), "side": torch.from_numpy(d.side[k]),
                "label": torch.from_numpy(d.labels[k].astype(np.float32)), "target": torch.from_numpy(t)}
