"""Doc 000 networks (sec. III-A): sparse heightmap (+ visual features) -> dense support heightmap.

* :class:`RigidTerrainNet` (III-A1): a fully convolutional encoder-decoder of 5 x 5 convolutions
  (two stride-2 stages, skip connections) that corrects a parameter-free push-pull fill of the
  sparse input (:func:`push_pull_fill`, a linear-time stand-in for linear interpolation, so the
  network starts from li-like maps and learns what li misses). Input ``(B, C, H, W)`` with ``H, W``
  multiples of 4 (any size: trained on crops, run on whole 256 x 256 maps); output ``(B, H, W)``
  heights in metres.
* :class:`SoftTerrainNet` (III-A2): a rigid sub-network ``h_r`` (the terrain "as if it were
  rigid", the one the reconstruction loss trains) and a soft-terrain adjustment that can only
  lower it: ``support = h_r - relu(h_r - s(x, h_r))`` (``s``: the predicted support level). ``forward`` returns the support;
  :meth:`SoftTerrainNet.forward_parts` returns ``(support, h_r)``.

Both are registered (on import) with :func:`terrainstudio.learn.checkpoint.register_architecture`
under ``"support_rigid_v1"`` and ``"support_soft_v1"`` (keyword arguments in the model card).

Example:
    >>> import torch
    >>> net = RigidTerrainNet(in_channels=2)
    >>> net(torch.zeros(1, 2, 64, 64)).shape
    torch.Size([1, 64, 64])
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["RigidTerrainNet", "SoftTerrainNet", "RIGID_ARCH", "SOFT_ARCH", "register"]

RIGID_ARCH = "support_rigid_v1"
SOFT_ARCH = "support_soft_v1"


def push_pull_fill(heights: torch.Tensor, known: torch.Tensor, min_size: int = 2) -> torch.Tensor:
    """Fill unknown cells from the known ones by a push-pull pyramid (normalised averaging).

    Push: halve the resolution repeatedly, averaging ``heights * known`` and ``known`` over 2 x 2
    blocks; pull: from the coarsest level up, a cell keeps its normalised average
    ``sum(h k) / sum(k)`` where any known cell contributes and takes the bilinear upsampling of the
    coarser fill elsewhere. Linear cost, no parameters, differentiable; any gap size is filled
    (an all-unknown map gives 0). A cheap stand-in for linear interpolation used as the base of the
    networks' prediction (they learn the correction).

    Args:
        heights: ``(B, H, W)`` (values at unknown cells are ignored); known: ``(B, H, W)`` 0 / 1.

    Returns:
        ``(B, H, W)`` heights equal to ``heights`` on known cells.
    """
    F = nn.functional
    hk = (heights * known)[:, None]
    k = known[:, None].to(heights.dtype)
    levels = [(hk, k)]
    while min(levels[-1][0].shape[-2:]) > min_size:
        a, b = levels[-1]
        levels.append((F.avg_pool2d(a, 2, ceil_mode=True), F.avg_pool2d(b, 2, ceil_mode=True)))
    fill = None
    for a, b in reversed(levels):
        own = a / b.clamp_min(1e-12)
        if fill is None:
            fill = torch.where(b > 0, own, torch.zeros_like(own))
        else:
            up = F.interpolate(fill, size=a.shape[-2:], mode="bilinear", align_corners=False)
            fill = torch.where(b > 0, own, up)
    return fill[:, 0]


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 5, stride=stride, padding=2), nn.LeakyReLU(0.1, inplace=True))


class _EncoderDecoder(nn.Module):
    def __init__(self, in_channels: int, width: int, zero_head: bool = True):
        super().__init__()
        w = int(width)
        self.e1 = _conv(in_channels, w)
        self.e2 = _conv(w, 2 * w, stride=2)
        self.e3 = _conv(2 * w, 2 * w, stride=2)
        self.e4 = _conv(2 * w, 2 * w)
        self.up2 = nn.ConvTranspose2d(2 * w, 2 * w, 4, stride=2, padding=1)
        self.d2 = _conv(4 * w, w)
        self.up1 = nn.ConvTranspose2d(w, w, 4, stride=2, padding=1)
        self.d1 = _conv(2 * w, w)
        self.head = nn.Conv2d(w, 1, 5, padding=2)
        if zero_head:  # the network starts as its base (the fill / the lower envelope)
            nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[-1] % 4 or x.shape[-2] % 4:
            raise ValueError(f"x: expected (B, C, H, W) with H, W multiples of 4, found {tuple(x.shape)}")
        a = self.e1(x)
        b = self.e2(a)
        c = self.e4(self.e3(b))
        d = self.d2(torch.cat([nn.functional.leaky_relu(self.up2(c), 0.1), b], 1))
        e = self.d1(torch.cat([nn.functional.leaky_relu(self.up1(d), 0.1), a], 1))
        return self.head(e)[:, 0]


class RigidTerrainNet(nn.Module):
    """Rigid sparse-to-dense network ``h_theta`` (doc 000 sec. III-A1).

    Args:
        in_channels: input channels (2: heights and known mask; 2 + F with visual features).
        width: channels of the first stage.

    ``forward(x: (B, C, H, W)) -> (B, H, W)``: the push-pull fill of the known heights
    (:func:`push_pull_fill`, channels 0 and 1) plus the encoder-decoder's correction, which sees the
    input channels and the fill.
    """

    def __init__(self, in_channels: int = 2, width: int = 16):
        super().__init__()
        self.in_channels = int(in_channels)
        self.net = _EncoderDecoder(self.in_channels + 1, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"x: expected (B, {self.in_channels}, H, W), found {tuple(x.shape)}")
        base = push_pull_fill(x[:, 0], x[:, 1])
        return base + self.net(torch.cat([x, base[:, None]], 1))


def smooth_lower_envelope(h: torch.Tensor, k: int = 5) -> torch.Tensor:
    """``(B, H, W)``: the ``k x k`` local minimum of ``h``, then a ``k x k`` mean (edge-replicated).

    Over vegetation the lowest nearby return lies deepest in the canopy, so this is a smooth
    surface below a rough top; on flat rigid ground it equals ``h``.
    """
    F = nn.functional
    p = k // 2
    lo = -F.max_pool2d(F.pad(-h[:, None], (p, p, p, p), mode="replicate"), k, stride=1)
    return F.avg_pool2d(F.pad(lo, (p, p, p, p), mode="replicate"), k, stride=1)[:, 0]


class SoftTerrainNet(nn.Module):
    """Soft-terrain network (doc 000 sec. III-A2): ``support = h_r - relu(diff) <= h_r``.

    ``h_r`` is a :class:`RigidTerrainNet` on all input channels (the terrain as if it were rigid,
    trained by the reconstruction loss). The soft-terrain adjustment predicts the level ``s`` of
    the rigid support beneath, ``s = e_1(h_r) + g(x, h_r, e_1, ..., e_n)`` with ``e_k`` the smooth
    lower envelopes of ``h_r`` over the windows ``envelopes`` (:func:`smooth_lower_envelope`; the
    wider ones see past a patch of tall vegetation to lower ground) and ``g`` an encoder-decoder
    that starts at zero, and ``diff = h_r - s``, so ``support = min(h_r, s)``: it can only lower ``h_r``, and a
    smooth ``s`` shaves a rough canopy without having to reproduce its roughness. ``forward``
    gives the support, ``forward(x, parts=True)`` / ``forward_parts`` ``(support, h_r)``.
    """

    def __init__(self, in_channels: int = 6, width: int = 16, soft_width: int = 12, envelopes=(5,)):
        super().__init__()
        self.in_channels = int(in_channels)
        self.envelopes = tuple(int(k) for k in envelopes)
        if not self.envelopes or any(k < 1 or k % 2 == 0 for k in self.envelopes):
            raise ValueError(f"envelopes: expected odd window sizes, found {envelopes!r}")
        self.rigid = RigidTerrainNet(self.in_channels, width)
        self.soft = _EncoderDecoder(self.in_channels + 1 + len(self.envelopes), soft_width)

    def forward_parts(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h_r = self.rigid(x)
        envs = [smooth_lower_envelope(h_r, k) for k in self.envelopes]
        level = envs[0] + self.soft(torch.cat([x, h_r[:, None]] + [e[:, None] for e in envs], 1))
        return h_r - torch.relu(h_r - level), h_r

    def forward(self, x: torch.Tensor, parts: bool = False):
        """``(B, H, W)`` support; with ``parts=True`` ``(support, h_r)`` (callable through DDP)."""
        out = self.forward_parts(x)
        return out if parts else out[0]


def register() -> None:
    """Register both architectures with the checkpoint registry (idempotent; done on import)."""
    from terrainstudio.learn.checkpoint import register_architecture

    register_architecture(RIGID_ARCH, RigidTerrainNet)
    register_architecture(SOFT_ARCH, SoftTerrainNet)


register()
