"""Learned support-terrain models (doc 000) as inference methods: every checkpoint folder of
``models/`` (and of each folder in ``TERRAINSTUDIO_MODELS`` or given to :func:`register_model_dirs`,
e.g. by ``terrainstudio serve --models DIR``) registers as a ``map`` method named after its folder,
whose version is the checkpoint's hash (so a retrained model never reuses old cached maps).

Registering reads only the model card (``card.json``); the weights are loaded (safetensors,
validated against the card) on the method's first run. A folder that is not a valid checkpoint is
skipped with its reason in :data:`LOAD_ERRORS` (listed by ``GET /api/methods``); a checkpoint of
another robot, or one that fails to load, fails its job with a message naming the problem.

Example:
    >>> register_model_dirs(["models"])                     # doctest: +SKIP
    [InferenceMethod(name='rigid_r_kkt', ...)]
"""

from __future__ import annotations

import json
import logging
import os
import threading
from pathlib import Path

import numpy as np

from ..registry import InferenceMethod, RunContext, list_methods, register_method

__all__ = ["default_model_dirs", "register_model_dirs", "LOAD_ERRORS", "SUPPORT_TASK", "is_checkpoint_dir"]

log = logging.getLogger("terrainstudio.infer")

SUPPORT_TASK = "support"
LOAD_ERRORS: dict[str, str] = {}  # folder -> why it is not offered
_LOADED: dict[str, tuple] = {}  # weights sha -> (model, card)
_LOCK = threading.Lock()
_BATCH = 4


def default_model_dirs() -> list[Path]:
    """The checkout's top-level ``models/`` (when present) and the folders of ``TERRAINSTUDIO_MODELS``
    (``os.pathsep``-separated)."""
    out = []
    repo_models = Path(__file__).resolve().parents[3] / "models"
    if repo_models.is_dir():
        out.append(repo_models)
    for p in os.environ.get("TERRAINSTUDIO_MODELS", "").split(os.pathsep):
        if p.strip():
            out.append(Path(p.strip()))
    return out


def is_checkpoint_dir(p: Path) -> bool:
    return (p / "card.json").is_file() and (p / "model.safetensors").is_file()


def _checkpoint_dirs(folder: Path) -> list[Path]:
    folder = Path(folder)
    if is_checkpoint_dir(folder):
        return [folder]
    if not folder.is_dir():
        LOAD_ERRORS[str(folder)] = "not a folder"
        return []
    return sorted(p for p in folder.iterdir() if p.is_dir() and (p / "card.json").is_file())


def _load(path: Path, sha: str):
    """(model, card) of a checkpoint, loaded once per weights hash."""
    from terrainstudio.learn.checkpoint import load_checkpoint
    import terrainstudio.learn.support.networks  # noqa: F401  (registers the architectures)

    with _LOCK:
        got = _LOADED.get(sha)
    if got is None:
        got = load_checkpoint(path, task=SUPPORT_TASK, map_location="cpu")
        got[0].eval()
        with _LOCK:
            _LOADED[sha] = got
    return got


def _make_run(path: Path, sha: str, robot: str):
    def run(ctx: RunContext) -> np.ndarray:
        from terrainstudio.learn.support.evaluate import predict_support_maps

        reader = ctx.reader
        if reader.robot_name != robot:
            raise ValueError(f"model {path.name!r}: expected a session of robot {robot!r} (it was trained for it), "
                             f"found {reader.robot_name!r}")
        model, card = _load(path, sha)
        idx = np.asarray(ctx.indices, int)
        out = []
        for s in range(0, len(idx), _BATCH):
            ctx.check_cancelled()
            out.append(predict_support_maps(model, card, reader, idx[s : s + _BATCH]))
            ctx.progress(min(s + _BATCH, len(idx)), len(idx), f"{path.name}: keyframe {int(idx[min(s + _BATCH, len(idx)) - 1])}")
        return np.concatenate(out) if out else np.zeros((0, 0, 0), np.float32)

    return run


def register_model_dirs(folders=None) -> list[InferenceMethod]:
    """Register every support-terrain checkpoint found in ``folders`` (default
    :func:`default_model_dirs`): a checkpoint folder itself or a folder of them."""
    from terrainstudio.learn.checkpoint import checkpoint_hash

    methods = []
    for folder in (default_model_dirs() if folders is None else [Path(f) for f in folders]):
        for d in _checkpoint_dirs(folder):
            try:
                card = json.loads((d / "card.json").read_text())
                if card.get("task") != SUPPORT_TASK:
                    continue
                if not (d / "model.safetensors").is_file():
                    raise ValueError("model.safetensors is missing")
                sha = checkpoint_hash(d)
                name = d.name
                known = {m.name: m for m in list_methods()}.get(name)
                if known is not None and known.version == sha:
                    methods.append(known)
                    continue
                if known is not None and not known.info.get("learned"):
                    raise ValueError(f"the name {name!r} is taken by a built-in method")
                soft = "soft" in str(card.get("architecture", {}).get("name", "")) or bool((card.get("extra") or {}).get("soft"))
                m = InferenceMethod(
                    name=name, version=sha, kind="map",
                    title=f"predict support terrain ({card.get('method')}{', soft' if soft else ''}; "
                          f"{card.get('robot')}; doc 000)",
                    run_keyframes=_make_run(d, sha, str(card.get("robot"))),
                )
                m.info = {"learned": True, "path": str(d),
                          "card": {k: card.get(k) for k in ("name", "method", "robot", "input_channels", "n_parameters", "git_commit")}}
                methods.append(register_method(m, replace=True))
                LOAD_ERRORS.pop(str(d), None)
            except Exception as exc:  # a broken folder must not hide the others
                LOAD_ERRORS[str(d)] = f"{type(exc).__name__}: {exc}"
                log.warning("model %s not offered: %s", d, exc)
    return methods


register_model_dirs()
