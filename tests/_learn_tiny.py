"""A tiny real training task for the learn/ tests: a two-layer conv net regressing a known
analytic function of a random field (target = 3x3 box mean of x plus 0.5 * x**2).

Run as a script (under torchrun in test_learn_trainer.py) it trains on the CPU and writes
each rank's seen sample indices to ``<seen_dir>/rank<r>.json``.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import Dataset

from terrainstudio.learn.checkpoint import register_architecture
from terrainstudio.learn.trainer import BaseTrainTask, TrainConfig, train

SIZE = 8


class TinyNet(nn.Module):
    def __init__(self, hidden: int = 8):
        super().__init__()
        self.conv1 = nn.Conv2d(1, hidden, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden, 1, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(torch.tanh(self.conv1(x)))


register_architecture("test_tiny_conv", TinyNet)


def target_of(x: torch.Tensor) -> torch.Tensor:
    """The analytic function the net learns: 3x3 box mean (zero padded) + 0.5 x^2."""
    return F.avg_pool2d(x, 3, stride=1, padding=1, count_include_pad=True) + 0.5 * x**2


class FieldDataset(Dataset):
    def __init__(self, n: int, seed: int):
        g = torch.Generator().manual_seed(seed)
        self.x = torch.randn(n, 1, SIZE, SIZE, generator=g)
        self.y = target_of(self.x)

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict:
        return {"x": self.x[i], "y": self.y[i], "index": i}


class TinyTask(BaseTrainTask):
    name = "tiny"

    def __init__(self, n_train: int = 64, n_val: int = 16, hidden: int = 8, noise: float = 0.0, seen_dir: str | None = None):
        self.hidden = hidden
        self.noise = noise
        self.train_set = FieldDataset(n_train, seed=1)
        self.val_set = FieldDataset(n_val, seed=2) if n_val else None
        self.seen_dir = seen_dir
        self.seen: dict[int, list[int]] = {}
        self.epoch = 0

    def build_model(self) -> nn.Module:
        return TinyNet(self.hidden)

    def architecture(self) -> dict:
        return {"name": "test_tiny_conv", "kwargs": {"hidden": self.hidden}}

    def train_dataset(self) -> Dataset:
        return self.train_set

    def val_dataset(self) -> Dataset | None:
        return self.val_set

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def training_step(self, model, batch, device):
        x = batch["x"].to(device)
        if self.noise:  # uses the global torch RNG: resume must restore it
            x = x + self.noise * torch.randn_like(x)
        loss = F.mse_loss(model(x), batch["y"].to(device))
        self.seen.setdefault(self.epoch, []).extend(int(i) for i in batch["index"])
        return loss, {"mse": loss.item()}

    @torch.no_grad()
    def validate(self, model, dataset, device) -> dict[str, float]:
        se, n = 0.0, 0
        for i in range(0, len(dataset), 8):
            x = dataset.x[i : i + 8].to(device)
            se += float(((model(x) - dataset.y[i : i + 8].to(device)) ** 2).sum())
            n += x.numel()
        return {"val_loss": se / n, "val_rmse": math.sqrt(se / n)}

    def card_info(self) -> dict:
        return {
            "method": "tiny",
            "robot": "none",
            "input_channels": ["x"],
            "data": [{"name": "synthetic", "path": "", "hash": "seed1", "split": "train"}],
            "options": {"noise": self.noise, "hidden": self.hidden},
        }


def main(argv: list[str]) -> None:
    out, seen_dir, batch_size, epochs = argv[0], argv[1], int(argv[2]), int(argv[3])
    task = TinyTask()
    cfg = TrainConfig(out_dir=out, epochs=epochs, batch_size=batch_size, lr=3e-3, device="cpu", threads=1, progress=False)
    result = train(task, cfg)
    rank = int(os.environ.get("RANK", "0"))
    Path(seen_dir).mkdir(parents=True, exist_ok=True)
    (Path(seen_dir) / f"rank{rank}.json").write_text(
        json.dumps({"seen": {str(k): v for k, v in task.seen.items()}, "best_epoch": result.card.metrics["epoch"]})
    )


if __name__ == "__main__":
    main(sys.argv[1:])
