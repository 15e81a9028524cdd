"""Doc 004 sec. III-B: the hold CNN with the camera-tilt side channel ("Mix-in"), and the linear
model of the sec. III-E baseline as a module (so both are safetensors checkpoints of one registry).

:class:`HoldNet`: four convolutions with 30, 30, 60, 60 kernels (``kernel`` x ``kernel``, padding
keeps the size), ReLU after each, 2 x 2 max-pooling after the 1st, 2nd and 4th; flatten; the side
channel ``(cos θ, sin θ, θ / 90°)`` concatenated ("mixed in"); two fully connected layers of 500
with ReLU; six outputs ``(l_f, l_h, x_f, y_f, x_h, y_h)``: ``l`` are logits (``p = sigmoid(l)``, the
two-class NLL of eq. 1 is the binary cross-entropy of ``l``), ``x, y`` the hold position in the
patch normalised to [0, 1]. ``channels`` picks the input channels (Table II "I only" / "D only"),
``side=False`` removes the side channel ("no angle"). ``input_scale``: a constant factor per input
channel applied first (the trainer's standardisation, ``HoldsOptions.standardize``; without it the
depth channel, a few thousandths after doc 004's normalisation, is about 18 times weaker than the
intensity: std 0.0085 against 0.15 on the sample wall).

Example:
    >>> import torch
    >>> net = HoldNet()
    >>> net(torch.zeros(4, 2, 60, 60), torch.zeros(4, 3)).shape
    torch.Size([4, 6])
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from terrainstudio.learn.checkpoint import register_architecture

__all__ = ["HoldNet", "LinearHoldModel", "CNN_ARCH", "LINEAR_ARCH", "CHANNELS"]

CNN_ARCH = "holds_cnn_v1"
LINEAR_ARCH = "holds_linear_v1"
CHANNELS = ("intensity", "depth")


def check_dropout(p) -> float:
    """A dropout rate as a float in [0, 1), else a ValueError that names it."""
    if not 0.0 <= float(p) < 1.0:
        raise ValueError(f"dropout: expected a probability in [0, 1), found {p!r}")
    return float(p)


class HoldNet(nn.Module):
    """Doc 004 Fig. 4. Input ``images: (B, C, 60, 60)`` (C = len(channels)), ``side: (B, 3)``;
    output ``(B, 6)``."""

    def __init__(self, channels: list[str] | tuple[str, ...] = CHANNELS, side: bool = True, kernel: int = 3,
                 patch: int = 60, widths: tuple[int, ...] = (30, 30, 60, 60), hidden: int = 500,
                 input_scale: list[float] | None = None, dropout: float = 0.0):
        super().__init__()
        # dropout on the two hidden fully connected layers while training (functional: the module
        # layout, hence the weights' names, is the same with and without it)
        self.dropout = check_dropout(dropout)
        bad = [c for c in channels if c not in CHANNELS]
        if bad or not channels:
            raise ValueError(f"channels: expected a non-empty subset of {list(CHANNELS)}, found {list(channels)}")
        self.channels = list(channels)
        self.index = [CHANNELS.index(c) for c in channels]
        if input_scale is not None and (len(input_scale) != len(channels) or not all(float(v) > 0 for v in input_scale)):
            raise ValueError(f"input_scale: expected {len(channels)} positive factors (one per channel), found {input_scale!r}")
        # a constant factor per input channel (the trainer's standardisation: 1 / the channel's std
        # over the training patches; part of the architecture, not a weight; None: 1)
        self.input_scale = None if input_scale is None else [float(v) for v in input_scale]
        self.register_buffer("_scale", torch.tensor(self.input_scale or [1.0] * len(channels), dtype=torch.float32)
                             .view(1, -1, 1, 1), persistent=False)
        self.use_side = bool(side)
        w1, w2, w3, w4 = widths
        p = kernel // 2
        self.features = nn.Sequential(
            nn.Conv2d(len(channels), w1, kernel, padding=p), nn.ReLU(inplace=True), nn.MaxPool2d(2),
            nn.Conv2d(w1, w2, kernel, padding=p), nn.ReLU(inplace=True), nn.MaxPool2d(2),
            nn.Conv2d(w2, w3, kernel, padding=p), nn.ReLU(inplace=True),
            nn.Conv2d(w3, w4, kernel, padding=p), nn.ReLU(inplace=True), nn.MaxPool2d(2),
        )
        n_flat = w4 * (patch // 8) ** 2
        self.fc = nn.Sequential(
            nn.Linear(n_flat + (3 if side else 0), hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, 6),
        )
        # the order the feature layers run in: a ReLU followed by a max-pooling runs after it, on a
        # quarter of the values (max and ReLU commute exactly: relu(max(a, b)) = max(relu(a), relu(b)))
        mods = list(self.features)
        order = list(range(len(mods)))
        for i in range(len(mods) - 1):
            if isinstance(mods[i], nn.ReLU) and isinstance(mods[i + 1], nn.MaxPool2d):
                order[i], order[i + 1] = order[i + 1], order[i]
        self._order = order

    def forward(self, images: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        """images: (B, 2, P, P) both channels (the unused one is dropped here); side: (B, 3)."""
        x = images[:, self.index] if images.shape[1] != len(self.index) else images
        if self.input_scale is not None:
            x = x * self._scale.to(x.dtype)
        fast = not torch.is_grad_enabled()
        for i in self._order:
            m = self.features[i]
            x = _max_pool2_nhwc(x) if fast and isinstance(m, nn.MaxPool2d) and _nhwc_even(x, m) else m(x)
        f = torch.flatten(x, 1)
        if self.use_side:
            f = torch.cat([f, side.to(f.dtype)], 1)
        if not (self.dropout and self.training):
            return self.fc(f)
        for m in self.fc:
            f = m(f)
            if isinstance(m, nn.ReLU):
                f = F.dropout(f, self.dropout, training=True)
        return f


def _nhwc_even(x: torch.Tensor, m: nn.MaxPool2d) -> bool:
    """Whether ``m`` is a 2 x 2 / stride 2 pooling of a channels-last ``x`` with even height and width."""
    return (m.kernel_size in (2, (2, 2)) and m.stride in (2, (2, 2)) and m.padding in (0, (0, 0))
            and m.dilation in (1, (1, 1)) and not m.ceil_mode and x.dim() == 4 and x.shape[2] % 2 == 0
            and x.shape[3] % 2 == 0 and x.is_contiguous(memory_format=torch.channels_last))


def _max_pool2_nhwc(x: torch.Tensor) -> torch.Tensor:
    """2 x 2 max-pooling of a channels-last (B, C, H, W) tensor with even H, W as two elementwise
    maxima over views of its memory: exactly ``F.max_pool2d(x, 2)`` (a maximum is exact), about 2x
    faster on this CPU at inference (no gradient through it: the trainer uses ``nn.MaxPool2d``)."""
    b, c, h, w = x.shape
    v = x.permute(0, 2, 3, 1).reshape(b, h // 2, 2, w // 2, 2 * c)  # (row pair, column pair x channels)
    r = torch.maximum(v[:, :, 0], v[:, :, 1])
    return torch.maximum(r[..., :c], r[..., c:]).permute(0, 3, 1, 2)


class LinearHoldModel(nn.Module):
    """The sec. III-E baseline as fitted by scikit-learn, in float64 buffers (explicit parameters,
    no pickle): standardisation ``z = (f - mean) / scale``, two linear SVM decision functions
    ``d = z W_c^T + b_c`` (foot, hand; ``p = sigmoid(d)``, positive when ``d > 0``) and four linear
    regressions of the hold position ``t = z W_r^T + b_r``. Input ``features: (B, 22)``; output
    ``(B, 6)`` like :class:`HoldNet` (decision values in place of the logits)."""

    def __init__(self, n_features: int = 22):
        super().__init__()
        d = torch.float64
        self.register_buffer("mean", torch.zeros(n_features, dtype=d))
        self.register_buffer("scale", torch.ones(n_features, dtype=d))
        self.register_buffer("w_cls", torch.zeros(2, n_features, dtype=d))
        self.register_buffer("b_cls", torch.zeros(2, dtype=d))
        self.register_buffer("w_reg", torch.zeros(4, n_features, dtype=d))
        self.register_buffer("b_reg", torch.full((4,), 0.5, dtype=d))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        z = (features.to(torch.float64) - self.mean) / self.scale
        return torch.cat([z @ self.w_cls.T + self.b_cls, z @ self.w_reg.T + self.b_reg], 1)


@register_architecture(CNN_ARCH)
def holds_cnn(channels: list[str] = list(CHANNELS), side: bool = True, kernel: int = 3,
              input_scale: list[float] | None = None, dropout: float = 0.0) -> nn.Module:
    return HoldNet(channels=channels, side=side, kernel=kernel, input_scale=input_scale, dropout=dropout)


@register_architecture(LINEAR_ARCH)
def holds_linear(n_features: int = 22) -> nn.Module:
    return LinearHoldModel(n_features)
