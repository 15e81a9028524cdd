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

__all__ = ["predict_patches", "predict_image", "is_linear", "load_hold_model", "network_outputs", "CHUNK"]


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


#: patches per forward pass of a CNN: the activations of 32 patches (conv1: 32 x 30 x 60 x 60 floats,
#: 14 MB) stay near the caches; one pass over all 266 of an image was 1.3-2x slower on this CPU
CHUNK = 32


def network_outputs(net, images, side, chunk: int = CHUNK) -> torch.Tensor:
    """Raw ``(N, 6)`` float32 outputs of a :class:`~.networks.HoldNet` on ``images (N, 2, P, P)``
    (any float dtype) and ``side (N, 3)``: eval mode (restored after), ``torch.inference_mode``,
    channels-last inputs, ``chunk`` patches per pass (each patch's outputs do not depend on the
    others: the same result as one pass, to float rounding)."""
    mode = net.training
    net.eval()
    try:
        with torch.inference_mode():
            out = torch.empty((len(images), 6), dtype=torch.float32)
            for a in range(0, len(images), chunk):
                im = torch.from_numpy(np.ascontiguousarray(images[a:a + chunk], dtype=np.float32))
                sd = torch.from_numpy(np.ascontiguousarray(side[a:a + chunk], dtype=np.float32))
                out[a:a + chunk] = net(im.contiguous(memory_format=torch.channels_last), sd)
            return out
    finally:
        net.train(mode)


def predict_patches(model, card, images: np.ndarray, side: np.ndarray, chunk: int = CHUNK) -> tuple[np.ndarray, np.ndarray]:
    """images: (N, 2, P, P) (intensity, depth); side: (N, 3) (cos θ, sin θ, θ/90°).
    Returns prob (N, 2) float64 and coords (N, 4) float64."""
    if is_linear(card):
        outs = []
        with torch.inference_mode():
            for a in range(0, len(images), 512):
                sd = np.asarray(side[a:a + 512], dtype=np.float32)
                f = hold_features(np.asarray(images[a:a + 512, 1], dtype=np.float32), np.arctan2(sd[:, 1], sd[:, 0]))
                outs.append(model(torch.from_numpy(f)).double().numpy())
        o = np.concatenate(outs) if outs else np.zeros((0, 6))
    else:
        o = network_outputs(model, images, side, chunk).double().numpy()
    return 1.0 / (1.0 + np.exp(-o[:, :2])), o[:, 2:]


def predict_image(model, card, rgb: np.ndarray, depth: np.ndarray, tilt: float,
                  config: PatchConfig | None = None) -> dict:
    """Doc 004 on one image. rgb: (H, W, 3) uint8; depth: (H, W) float m; tilt: rad.

    Returns arrays: ``centers (N, 2)``, ``origin (N, 2)``, ``size (N,)``, ``depth_valid (N,)``,
    ``prob (N, 2)`` (0 where the patch has no depth), ``foot_xy``, ``hand_xy`` ``(N, 2)`` image px.
    The model runs on the patches with depth only (a patch without depth, sky, is never a hold:
    probability 0, positions at the patch centre).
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
    keep = np.flatnonzero(prop.depth_valid)
    prob, coords = np.zeros((len(prop), 2)), np.full((len(prop), 4), 0.5)
    if len(keep):
        prob[keep], coords[keep] = predict_patches(model, card, patches[keep], np.tile(side_channels(float(tilt)), (len(keep), 1)))
    s = prop.size[:, None].astype(np.float64)
    o = prop.origin.astype(np.float64)
    return {"centers": prop.centers, "origin": prop.origin, "size": prop.size, "depth_valid": prop.depth_valid,
            "prob": prob, "foot_xy": o + coords[:, 0:2] * s, "hand_xy": o + coords[:, 2:4] * s}
