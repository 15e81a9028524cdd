"""Datasets, networks, losses, training and evaluation (docs/LEARN.md).

The foundation shared by every learned model: ``trainer`` (TrainConfig, TrainTask, train),
``checkpoint`` (ModelCard, safetensors checkpoints, architecture registry, content hashes) and
``splits`` (by session, by time blocks with a guard gap). Names are imported lazily so that
``import terrainstudio.learn`` does not import torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "trainer": ["BaseTrainTask", "TrainConfig", "TrainResult", "TrainTask", "seed_everything", "train"],
    "checkpoint": [
        "MAX_CHECKPOINT_BYTES",
        "ModelCard",
        "architectures",
        "build_model",
        "check_checkpoint_size",
        "checkpoint_hash",
        "data_entry",
        "git_commit",
        "load_checkpoint",
        "read_card",
        "register_architecture",
        "save_checkpoint",
        "session_content_hash",
        "write_card",
    ],
    "splits": ["split_by_session", "split_by_time_blocks"],
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'terrainstudio.learn' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
