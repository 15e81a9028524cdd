"""The attitude predictor of doc 002: six regressors (linear / PWC / GP x roll / pitch) in one checkpoint.

Stored without pickle in the checkpoint folder layout of ``learn/checkpoint.py``: every fitted
parameter is an array of ``model.safetensors`` (names ``<method>.<angle>.<param>``), the settings
and the feature names in ``card.json`` (a :class:`~terrainstudio.learn.checkpoint.ModelCard`,
architecture ``attitude_regressors``; the card's ``weights_sha256`` is checked on load).

Example:
    >>> m = AttitudeModel.load("models/attitude")                      # doctest: +SKIP
    >>> out = m.predict_samples(samples)                                # doctest: +SKIP
    >>> out["gp"]["pitch"].shape == samples.pitch.shape                 # doctest: +SKIP
    True
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .dataset import ATTITUDE_ROBOT, AttitudeDataConfig, AttitudeSamples
from .features import HaarPool
from .regression import GPRegressor, LinearRegressor, PWCRegressor

__all__ = ["AttitudeModel", "METHODS", "ANGLES", "ARCHITECTURE"]

METHODS = ("linear", "pwc", "gp")
ANGLES = ("roll", "pitch")
ARCHITECTURE = "attitude_regressors"
_CLASSES = {"linear": LinearRegressor, "pwc": PWCRegressor, "gp": GPRegressor}


@dataclass
class AttitudeModel:
    """Fitted regressors ``regressors[method][angle]`` over one Haar pool."""

    data_config: AttitudeDataConfig = field(default_factory=AttitudeDataConfig)
    regressors: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.pool = HaarPool(self.data_config.roi_shape)

    @property
    def methods(self) -> list[str]:
        return [m for m in METHODS if m in self.regressors]

    def needed_features(self) -> np.ndarray:
        """Feature indices any regressor uses (the only ones computed at prediction)."""
        idx = [r.selected for per in self.regressors.values() for r in per.values()]
        return np.unique(np.concatenate(idx)) if idx else np.zeros(0, np.int64)

    def predict_rois(self, heights: np.ndarray, variance: np.ndarray, flippers: np.ndarray, with_std: bool = False) -> dict:
        """``{method: {"roll": (B,), "pitch": (B,)}}`` rad from gap-free ROIs ``(B, 20, 5)``.

        With ``with_std`` the GP entries also hold ``"roll_std"`` / ``"pitch_std"`` (eq. 3.18).
        """
        need = self.needed_features()
        F = self.pool.compute(heights, variance, flippers, index=need)
        col = {int(k): i for i, k in enumerate(need)}
        out: dict = {}
        for method, per in self.regressors.items():
            out[method] = {}
            for angle, reg in per.items():
                Xs = F[:, [col[int(k)] for k in reg.selected]]
                if method == "gp" and with_std:
                    mean, std = reg.predict_selected(Xs, return_std=True)
                    out[method][angle], out[method][f"{angle}_std"] = mean, std
                else:
                    out[method][angle] = reg.predict_selected(Xs)
        return out

    def predict_samples(self, s: AttitudeSamples, with_std: bool = False) -> dict:
        return self.predict_rois(s.heights, s.variance, s.flippers, with_std)

    # -------------------------------------------------------------------------- storage
    def arrays(self) -> dict[str, np.ndarray]:
        out = {}
        for method, per in self.regressors.items():
            for angle, reg in per.items():
                for k, v in reg.to_arrays().items():
                    out[f"{method}.{angle}.{k}"] = np.ascontiguousarray(v)
        return out

    def save(self, out_dir, name: str | None = None, data: list[dict] | None = None, metrics: dict | None = None, train_time_s: float = 0.0) -> Path:
        """Write ``model.safetensors`` + ``card.json`` + ``README.md`` (no pickle)."""
        import datetime as _dt

        from safetensors.numpy import save as st_save

        from ..checkpoint import CARD_FILE, README_FILE, WEIGHTS_FILE, ModelCard, _atomic_write, git_commit, render_card_markdown

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        arrays = self.arrays()
        blob = st_save(arrays, metadata={"format": "np", "terrainstudio_task": "attitude"})
        card = ModelCard(
            name=name or out.name,
            task="attitude",
            method="linear+pwc+gp",
            robot=ATTITUDE_ROBOT,
            architecture={"name": ARCHITECTURE, "kwargs": {}, "module": __name__},
            input_channels=["elevation", "variance", "flipper_front", "flipper_hind"],
            data=list(data or []),
            config={"data": self.data_config.to_dict(), "methods": self.methods, **self.info.get("config", {})},
            git_commit=git_commit(Path(__file__)),
            metrics=dict(metrics or {}),
            train_time_s=float(train_time_s),
            n_parameters=int(sum(a.size for a in arrays.values())),
            weights_sha256=hashlib.sha256(blob).hexdigest(),
            created=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            extra={"selected_features": {f"{m}.{a}": [self.pool.names[int(k)] for k in r.selected] for m, per in self.regressors.items() for a, r in per.items()},
                   **{k: v for k, v in self.info.items() if k != "config"}},
        )
        _atomic_write(out / WEIGHTS_FILE, blob)
        _atomic_write(out / CARD_FILE, card.to_json().encode())
        _atomic_write(out / README_FILE, render_card_markdown(card).encode())
        return out

    @classmethod
    def load(cls, path) -> "AttitudeModel":
        """Read a checkpoint written by :meth:`save`; ``ValueError`` naming what is wrong."""
        from safetensors.numpy import load as st_load

        from ..checkpoint import WEIGHTS_FILE, read_card

        root = Path(path)
        if not root.is_dir():
            raise ValueError(f"attitude model {root}: not a folder")
        card = read_card(root)
        if card.task != "attitude" or card.architecture.get("name") != ARCHITECTURE:
            raise ValueError(f"attitude model {root}: a checkpoint of task {card.task!r} ({card.architecture.get('name')}), not an attitude model")
        wpath = root / WEIGHTS_FILE
        if not wpath.is_file():
            raise ValueError(f"attitude model {root}: {WEIGHTS_FILE} not found")
        blob = wpath.read_bytes()
        if hashlib.sha256(blob).hexdigest() != card.weights_sha256:
            raise ValueError(f"attitude model {root}: {WEIGHTS_FILE} does not match the card's weights_sha256 (changed or corrupted)")
        arrays = st_load(blob)
        cfg = AttitudeDataConfig.from_dict(card.config["data"])
        regs: dict = {}
        for method in card.config["methods"]:
            regs[method] = {}
            for angle in ANGLES:
                pre = f"{method}.{angle}."
                sub = {k[len(pre):]: v for k, v in arrays.items() if k.startswith(pre)}
                if not sub:
                    raise ValueError(f"attitude model {root}: no arrays {pre}* in {WEIGHTS_FILE}")
                regs[method][angle] = _CLASSES[method].from_arrays(sub)
        m = cls(cfg, regs, {k: v for k, v in card.extra.items() if k != "selected_features"})
        m.card = card
        return m
