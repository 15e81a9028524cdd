"""Running a hold model (CNN or the linear baseline) on patches and on whole images.

``predict_patches(model, card, images, side)`` -> ``(prob (N, 2), coords (N, 4))``;
``predict_image(model, card, rgb, depth, tilt)`` runs the doc 004 region proposal and the model on
one RGB-D image and returns every patch's centre, size, probabilities and the regressed hold
positions in image pixels (``x = x0 + x_f s``), the JSON the paint panel draws.
"""

from __future__ import annotations

import numpy as np
import torch

from terrainstudio.labels.patches import PatchConfig, extract_patches, propose_regions, side_channels

from .features import hold_features
from .networks import LINEAR_ARCH

__all__ = ["predict_patches", "predict_image", "is_linear", "load_hold_model"]


def is_linear(card) -> bool:
    return card.architecture.get("name") == LINEAR_ARCH


def load_hold_model(path):
    """``(model, card)`` of a hold checkpoint (``ValueError`` naming the problem: see load_checkpoint)."""
    from terrainstudio.learn.checkpoint import load_checkpoint

    from . import networks  # noqa: F401  (registers the architectures)

    model, card = load_checkpoint(path, task="holds")
    if not is_linear(card):  # NHWC convolutions: 1.6x faster on this CPU (same weights)
        model = model.to(memory_format=torch.channels_last)
    return model, card


@torch.no_grad()
def predict_patches(model, card, images: np.ndarray, side: np.ndarray, chunk: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """images: (N, 2, P, P) (intensity, depth); side: (N, 3) (cos θ, sin θ, θ/90°).
    Returns prob (N, 2) float64 and coords (N, 4) float64."""
    n = images.shape[0]
    outs = []
    linear = is_linear(card)
    for a in range(0, n, chunk):
        im = np.asarray(images[a:a + chunk], dtype=np.float32)
        sd = np.asarray(side[a:a + chunk], dtype=np.float32)
        if linear:
            tilt = np.arctan2(sd[:, 1], sd[:, 0])
            out = model(torch.from_numpy(hold_features(im[:, 1], tilt)))
        else:
            out = model(torch.from_numpy(im).contiguous(memory_format=torch.channels_last), torch.from_numpy(sd))
        outs.append(out.double().numpy())
    o = np.concatenate(outs) if outs else np.zeros((0, 6))
    return 1.0 / (1.0 + np.exp(-o[:, :2])), o[:, 2:]


def predict_image(model, card, rgb: np.ndarray, depth: np.ndarray, tilt: float,
                  config: PatchConfig | None = None) -> dict:
    """Doc 004 on one image. rgb: (H, W, 3) uint8; depth: (H, W) float m; tilt: rad.

    Returns arrays: ``centers (N, 2)``, ``origin (N, 2)``, ``size (N,)``, ``depth_valid (N,)``,
    ``prob (N, 2)`` (0 where the patch has no depth), ``foot_xy``, ``hand_xy`` ``(N, 2)`` image px.
    """
    cfg = config or PatchConfig()
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth: expected an (H, W) depth image, found shape {depth.shape}")
    if np.asarray(rgb).shape[:2] != depth.shape:
        raise ValueError(f"rgb: expected the depth image's size {depth.shape[1]} x {depth.shape[0]}, "
                         f"found {np.asarray(rgb).shape[1]} x {np.asarray(rgb).shape[0]}")
    prop = propose_regions(depth, cfg)
    patches = extract_patches(rgb, depth, prop, cfg)
    side = np.tile(side_channels(float(tilt)), (len(prop), 1))
    prob, coords = predict_patches(model, card, patches, side)
    prob = np.where(prop.depth_valid[:, None], prob, 0.0)
    s = prop.size[:, None].astype(np.float64)
    o = prop.origin.astype(np.float64)
    return {"centers": prop.centers, "origin": prop.origin, "size": prop.size, "depth_valid": prop.depth_valid,
            "prob": prob, "foot_xy": o + coords[:, 0:2] * s, "hand_xy": o + coords[:, 2:4] * s}
