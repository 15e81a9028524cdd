"""The doc 001 network (sec. II-C, Fig. 4): ERFNet with two skip-connection blocks, two heads.

ERFNet (Romera et al.): downsampler blocks (a stride-2 3 x 3 convolution concatenated with a 2 x 2
max pool), *non-bottleneck-1D* residual blocks (3 x 1 and 1 x 3 factorised convolutions, the
second pair dilated), transposed-convolution upsamplers. Doc 001 adds two skip blocks in the
decoder: encoder and decoder tensors are concatenated, one non-bottleneck-1D layer is applied,
then a 1 x 1 convolution reduces the channels. This module keeps that layout at a width that
trains on a CPU (``widths = (16, 32, 64)``, ERFNet: 16, 64, 128) and ends in one output tensor of
``n_classes + 2`` channels: the class logits, the ground reaction score's mean and its log
standard deviation (the heads of eq. 2).

Registered (on import) under ``"terrain_erfnet_skip_v1"`` with
:func:`terrainstudio.learn.checkpoint.register_architecture`.

Example:
    >>> import torch
    >>> net = TerrainERFNet(n_classes=5)
    >>> out = net(torch.zeros(2, 3, 120, 160))
    >>> out["logits"].shape, out["score"].shape, out["log_sigma"].shape
    (torch.Size([2, 5, 120, 160]), torch.Size([2, 120, 160]), torch.Size([2, 120, 160]))
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from terrainstudio.learn.checkpoint import register_architecture

__all__ = ["TerrainERFNet", "ARCH", "NonBottleneck1D", "Downsampler", "SkipBlock"]

ARCH = "terrain_erfnet_skip_v1"


class Downsampler(nn.Module):
    """ERFNet downsampler: ``concat(conv3x3 stride 2 (out - in channels), maxpool 2x2)`` + BN + ReLU."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout - cin, 3, stride=2, padding=1, bias=True)
        self.bn = nn.BatchNorm2d(cout, eps=1e-3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.cat([self.conv(x), F.max_pool2d(x, 2, ceil_mode=True)[..., : (x.shape[-2] + 1) // 2, : (x.shape[-1] + 1) // 2]], 1)
        return F.relu(self.bn(y))


class NonBottleneck1D(nn.Module):
    """ERFNet's residual block: 3x1, 1x3, BN, ReLU, dilated 3x1, dilated 1x3, BN, dropout, + x."""

    def __init__(self, ch: int, dilation: int = 1, dropout: float = 0.0):
        super().__init__()
        d = dilation
        self.c1 = nn.Conv2d(ch, ch, (3, 1), padding=(1, 0))
        self.c2 = nn.Conv2d(ch, ch, (1, 3), padding=(0, 1))
        self.bn1 = nn.BatchNorm2d(ch, eps=1e-3)
        self.c3 = nn.Conv2d(ch, ch, (3, 1), padding=(d, 0), dilation=(d, 1))
        self.c4 = nn.Conv2d(ch, ch, (1, 3), padding=(0, d), dilation=(1, d))
        self.bn2 = nn.BatchNorm2d(ch, eps=1e-3)
        self.drop = nn.Dropout2d(dropout) if dropout > 0 else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.c1(x))
        y = F.relu(self.bn1(self.c2(y)))
        y = F.relu(self.c3(y))
        y = self.drop(self.bn2(self.c4(y)))
        return F.relu(x + y)


class SkipBlock(nn.Module):
    """Doc 001's skip connection block: ``concat(encoder, decoder)`` -> non-bottleneck-1D -> 1x1 conv."""

    def __init__(self, ch_dec: int, ch_enc: int):
        super().__init__()
        self.nb = NonBottleneck1D(ch_dec + ch_enc)
        self.reduce = nn.Conv2d(ch_dec + ch_enc, ch_dec, 1)

    def forward(self, dec: torch.Tensor, enc: torch.Tensor) -> torch.Tensor:
        return self.reduce(self.nb(torch.cat([dec, enc], 1)))


class Upsampler(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = nn.ConvTranspose2d(cin, cout, 3, stride=2, padding=1, output_padding=1)
        self.bn = nn.BatchNorm2d(cout, eps=1e-3)

    def forward(self, x: torch.Tensor, size) -> torch.Tensor:
        y = F.relu(self.bn(self.conv(x)))
        return y[..., : size[0], : size[1]]


class TerrainERFNet(nn.Module):
    """ERFNet + skip connections with a class head and a score head (mean, log sigma).

    Args:
        n_classes: terrain classes (model class ``k`` = ``class_names[k]`` of the model card).
        widths: channels at 1/2, 1/4 and 1/8 resolution.
        n_mid: non-bottleneck blocks at 1/4; dilations: of the blocks at 1/8 (ERFNet: 2, 4, 8, 16 twice).
        dropout: in the 1/8 blocks.

    Input ``(B, 3, H, W)`` RGB in [0, 1] (any size; normalised inside); ``forward`` returns
    ``{"logits": (B, C, H, W), "score": (B, H, W), "log_sigma": (B, H, W)}``.
    """

    def __init__(self, n_classes: int = 5, widths=(16, 32, 64), n_mid: int = 2, dilations=(2, 4, 8, 16),
                 dropout: float = 0.05):
        super().__init__()
        w1, w2, w3 = (int(w) for w in widths)
        self.n_classes = int(n_classes)
        self.register_buffer("mean", torch.tensor([0.45, 0.45, 0.4]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.25, 0.25, 0.25]).view(1, 3, 1, 1), persistent=False)
        self.down1 = Downsampler(3, w1)
        self.down2 = Downsampler(w1, w2)
        self.enc2 = nn.Sequential(*[NonBottleneck1D(w2) for _ in range(n_mid)])
        self.down3 = Downsampler(w2, w3)
        self.enc3 = nn.Sequential(*[NonBottleneck1D(w3, d, dropout) for d in dilations])
        self.up3 = Upsampler(w3, w2)
        self.skip2 = SkipBlock(w2, w2)
        self.dec2 = NonBottleneck1D(w2)
        self.up2 = Upsampler(w2, w1)
        self.skip1 = SkipBlock(w1, w1)
        self.dec1 = NonBottleneck1D(w1)
        self.head = nn.ConvTranspose2d(w1, self.n_classes + 2, 2, stride=2)

    def forward(self, rgb: torch.Tensor) -> dict[str, torch.Tensor]:
        H, W = rgb.shape[-2:]
        x = (rgb - self.mean) / self.std
        e1 = self.down1(x)  # 1/2
        e2 = self.enc2(self.down2(e1))  # 1/4
        e3 = self.enc3(self.down3(e2))  # 1/8
        d2 = self.dec2(self.skip2(self.up3(e3, e2.shape[-2:]), e2))
        d1 = self.dec1(self.skip1(self.up2(d2, e1.shape[-2:]), e1))
        out = self.head(d1)[..., :H, :W]
        C = self.n_classes
        return {"logits": out[:, :C], "score": out[:, C], "log_sigma": out[:, C + 1].clamp(-6.0, 4.0)}


@register_architecture(ARCH)
def _build(**kwargs) -> TerrainERFNet:
    return TerrainERFNet(**kwargs)
