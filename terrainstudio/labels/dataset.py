"""A torch Dataset of camera images with their sparse terrain-label masks (doc 001 sec. II-C:
the cross-entropy loss is applied only where labels exist, i.e. where the mask is > 0).

Example:
    >>> ds = TerrainLabelDataset("sample_data/run", masks_dir="sample_data/run/derived/labels")  # doctest: +SKIP
    >>> image, mask = ds[0]      # (3, h, w) float32 in [0, 1], (h, w) int64 (0 = unlabelled)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .propagate import MASK_DIR

__all__ = ["TerrainLabelDataset"]


class TerrainLabelDataset:
    """``(image, sparse mask)`` pairs of one session's cameras.

    Args:
        session: a session folder or an open SessionReader.
        masks_dir: folder holding ``masks/<camera>/<m:06d>.png`` (an export / propagation output;
            default ``<session>/derived/labels``).
        cameras: cameras to include (default: every camera that has masks).
        only_labelled: skip images whose mask has no labelled pixel.
        every: keep every ``every``-th image (doc 001 trains on every tenth image).
        transform: optional ``f(image, mask) -> (image, mask)`` applied to the tensors.

    Items: ``image (3, h, w) float32`` in [0, 1] (RGB), ``mask (h, w) int64`` class ids.
    """

    def __init__(self, session, masks_dir: str | Path | None = None, cameras: list[str] | None = None,
                 only_labelled: bool = True, every: int = 1, transform=None):
        import cv2

        if isinstance(session, (str, Path)):
            from terrainstudio.sessions import SessionReader

            session = SessionReader(Path(session))
        self.reader = session
        root = Path(masks_dir) if masks_dir is not None else Path(session.path) / "derived" / "labels"
        if not (root / MASK_DIR).is_dir():
            raise ValueError(f"masks_dir: expected a folder with {MASK_DIR}/<camera>/*.png (run export-labels "
                             f"--format png first), found none under {str(root)!r}")
        if int(every) < 1:
            raise ValueError(f"every: expected an integer >= 1, found {every}")
        self.root = root
        self.transform = transform
        cams = cameras if cameras is not None else sorted(p.name for p in (root / MASK_DIR).iterdir() if p.is_dir())
        items: list[tuple[str, int, Path]] = []
        for c in cams:
            if c not in session.cameras:
                raise ValueError(f"cameras: expected cameras of the session {session.cameras}, found {c!r}")
            files = sorted((root / MASK_DIR / c).glob("*.png"))
            for f in files[:: int(every)]:
                if only_labelled:
                    m = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
                    if m is None or not np.any(m):
                        continue
                items.append((c, int(f.stem), f))
        self.items = items

    def __len__(self) -> int:
        return len(self.items)

    def mask(self, i: int) -> np.ndarray:
        """``(h, w) uint8`` mask of item ``i``."""
        import cv2

        m = cv2.imread(str(self.items[i][2]), cv2.IMREAD_UNCHANGED)
        if m is None:
            raise ValueError(f"mask file {self.items[i][2]}: expected an 8-bit PNG, found unreadable data")
        return m

    def __getitem__(self, i: int):
        import torch

        if not -len(self) <= i < len(self):
            raise IndexError(f"index: expected 0 <= i < {len(self)}, found {i}")
        cam, m, _ = self.items[i]
        rgb = self.reader.image(cam, m)
        mask = self.mask(i)
        if mask.shape != rgb.shape[:2]:
            raise ValueError(f"mask of {cam}/{m}: expected shape {rgb.shape[:2]} like the image, found {mask.shape}")
        image = torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))).float() / 255.0
        target = torch.from_numpy(mask.astype(np.int64))
        if self.transform is not None:
            image, target = self.transform(image, target)
        return image, target
