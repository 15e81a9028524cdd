"""A CoT model checkpoint: every (learner, feature set) of Table I in one folder, without pickles.

Layout (the checkpoint layout of ``learn/checkpoint.py``)::

    model.safetensors   float64 arrays, named "<learner>/<colour>/<geometry>/<array>"
    card.json           the ModelCard; architecture = {"name": "cot_table1", "kwargs": {...}} and
                        extra["learners"] = {"<learner>/<colour>/<geometry>": learner config JSON}
    README.md           rendered from the card
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .features import FEATURE_COLUMNS, feature_set_columns
from .learners import CotLearner, learner_from_state

__all__ = ["CotModel", "save_cot_model", "load_cot_model", "ARCHITECTURE"]

ARCHITECTURE = "cot_table1"


@dataclass
class CotModel:
    """Learners keyed by ``(learner, colour, geometry)``; each sees the columns of its feature set."""

    learners: dict[tuple[str, str, str], CotLearner]
    info: dict = field(default_factory=dict)

    def predict(self, key: tuple[str, str, str], F: np.ndarray) -> np.ndarray:
        """CoT from full feature rows ``F (M, 23)`` with the learner ``key``."""
        if key not in self.learners:
            raise ValueError(f"model: no learner {'/'.join(key)}; it has {sorted('/'.join(k) for k in self.learners)[:6]}...")
        return self.learners[key].predict(F[:, feature_set_columns(key[1], key[2])])

    def best(self) -> tuple[str, str, str]:
        """The key with the lowest held-out mean error recorded in ``info['table']`` (else the first)."""
        rows = [r for r in self.info.get("table", []) if tuple(r["key"]) in self.learners and np.isfinite(r["mean"])]
        return tuple(min(rows, key=lambda r: r["mean"])["key"]) if rows else next(iter(self.learners))


def save_cot_model(out_dir, model: CotModel, name: str, data: list[dict], config: dict, metrics: dict, train_time_s: float) -> Path:
    """Write a :class:`CotModel` as a checkpoint folder (card + safetensors)."""
    from safetensors.numpy import save

    from terrainstudio.learn.checkpoint import ModelCard, git_commit, write_card

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {}
    configs: dict[str, dict] = {}
    for key, lr in model.learners.items():
        k = "/".join(key)
        configs[k] = lr.config()
        for a, v in lr.state().items():
            arrays[f"{k}/{a}"] = np.ascontiguousarray(v, np.float64)
    data_bytes = save(arrays, metadata={"format": "np", "terrainstudio": "cot_table1"})
    (out / "model.safetensors").write_bytes(data_bytes)
    import hashlib

    card = ModelCard(
        name=name, task="cost_of_transport", method="doc 003 Table I: SVR, regression tree, IGMN, Hoeffding tree x 24 feature sets",
        robot=str(config.get("robot", "quadruped")), architecture={"name": ARCHITECTURE, "kwargs": {"feature_columns": FEATURE_COLUMNS}},
        input_channels=list(FEATURE_COLUMNS), data=data, config=config, git_commit=git_commit(), metrics=metrics,
        train_time_s=float(train_time_s), n_parameters=int(sum(v.size for v in arrays.values())),
        weights_sha256=hashlib.sha256(data_bytes).hexdigest(),
        created=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        extra={"learners": configs, **model.info},
    )
    write_card(out, card)
    return out


def load_cot_model(path) -> CotModel:
    """Read a checkpoint written by :func:`save_cot_model` (``ValueError`` naming what is wrong)."""
    from safetensors.numpy import load_file

    from terrainstudio.learn.checkpoint import file_sha256, read_card

    root = Path(path)
    card = read_card(root)
    if card.architecture.get("name") != ARCHITECTURE:
        raise ValueError(f"checkpoint {root}: expected a CoT model (architecture {ARCHITECTURE}), found {card.architecture.get('name')!r}")
    weights = root / "model.safetensors"
    if file_sha256(weights) != card.weights_sha256:
        raise ValueError(f"checkpoint {root}: model.safetensors does not match the card's weights_sha256")
    arrays = load_file(str(weights))
    learners = {}
    for k, cfg in card.extra["learners"].items():
        state = {a[len(k) + 1:]: v for a, v in arrays.items() if a.startswith(k + "/")}
        learners[tuple(k.split("/"))] = learner_from_state(cfg, state)
    info = {a: b for a, b in card.extra.items() if a != "learners"}
    info["card"] = card
    return CotModel(learners, info)
