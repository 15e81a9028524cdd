"""The method registry: every on-demand inference method (physics baselines now, learned models
later) is an :class:`InferenceMethod` registered under a unique name.

A method has a ``kind``:

* ``"map"`` -- produces one support heightmap per keyframe (robot-centric, the grid of the
  keyframe's input map); the result is a ``(K, H, W)`` float32 stack in the cache;
* ``"pose"`` -- produces roll, pitch, z per frame (in the frame of the keyframe map the pose was
  solved on); the result is ``(N,)`` arrays in the cache.

``run_keyframes`` / ``run_frames`` receive a :class:`RunContext` (the session reader, the requested
indices, a progress callback and a cancel flag) and must return values for exactly the requested
indices. ``version`` is part of the cache key: bump it whenever the method's output changes.

A learned model plugs in with::

    from terrainstudio.infer.registry import InferenceMethod, register_method
    register_method(InferenceMethod(name="r+kkt", version="1", kind="map", title="...",
                                    run_keyframes=my_fn))

and modules listed in :data:`PLUGIN_MODULES` (or the ``TERRAINSTUDIO_INFER_PLUGINS`` environment
variable, comma separated) are imported on first use so that they can register themselves.
"""

from __future__ import annotations

import importlib
import logging
import os
import threading
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

__all__ = [
    "InferenceMethod",
    "RunContext",
    "Cancelled",
    "register_method",
    "unregister_method",
    "get_method",
    "list_methods",
    "PLUGIN_MODULES",
]

log = logging.getLogger("terrainstudio.infer")

PLUGIN_MODULES: list[str] = [
    "terrainstudio.infer.methods.baselines",
    "terrainstudio.infer.methods.learned",  # every support-terrain checkpoint of models/
]


class Cancelled(Exception):
    """Raised inside a method when its job was cancelled."""


@dataclass
class RunContext:
    """What a method run receives.

    Attributes:
        reader: the :class:`~terrainstudio.sessions.SessionReader`.
        indices: ``(M,)`` keyframe indices (map methods) or frame indices (pose methods).
        params: method parameters (already validated against ``InferenceMethod.params``).
        progress: ``progress(done, total, message="")``.
        cancel_event: set when the job is cancelled; call :meth:`check_cancelled` often.
        cache: the :class:`~terrainstudio.infer.cache.ResultCache` (methods may read other methods'
            results from it, e.g. the pose method reads the "li" maps).
    """

    reader: Any
    indices: np.ndarray
    params: dict
    progress: Callable[..., None] = lambda done, total, message="": None
    cancel_event: threading.Event = field(default_factory=threading.Event)
    cache: Any = None

    def check_cancelled(self) -> None:
        if self.cancel_event.is_set():
            raise Cancelled()


@dataclass
class InferenceMethod:
    """One registered method.

    Attributes:
        name: unique name (``"li"``, ``"pose"``, a model name).
        version: bumped when results change (part of the cache key).
        kind: ``"map"`` or ``"pose"``.
        title: one line for the UI.
        params: default parameters (name -> default value); requests may override only these.
        run_keyframes: for ``kind="map"``: ``fn(ctx) -> (M, H, W) float32`` for ``ctx.indices``.
        run_frames: for ``kind="pose"``: ``fn(ctx) -> dict(roll, pitch, z, max_violation: (M,),
            converged: (M,) bool)`` for ``ctx.indices``.
        depends_on: names of methods whose cached results this one reads (run first when needed).
    """

    name: str
    version: str
    kind: str
    title: str
    params: dict = field(default_factory=dict)
    run_keyframes: Callable[[RunContext], np.ndarray] | None = None
    run_frames: Callable[[RunContext], dict] | None = None
    depends_on: Callable[[dict], list[str]] | None = None
    info: dict = field(default_factory=dict)  # extra facts for the UI (learned models: their card)

    def __post_init__(self) -> None:
        if self.kind not in ("map", "pose"):
            raise ValueError(f"kind: expected 'map' or 'pose', found {self.kind!r}")
        if self.kind == "map" and self.run_keyframes is None:
            raise ValueError(f"method {self.name!r}: a 'map' method needs run_keyframes")
        if self.kind == "pose" and self.run_frames is None:
            raise ValueError(f"method {self.name!r}: a 'pose' method needs run_frames")

    def resolve_params(self, params: dict | None) -> dict:
        """Defaults updated with ``params``; unknown names raise ValueError."""
        params = dict(params or {})
        unknown = sorted(set(params) - set(self.params))
        if unknown:
            raise ValueError(f"params: method {self.name!r} accepts {sorted(self.params)}, found unknown {unknown}")
        out = dict(self.params)
        out.update(params)
        return out

    def describe(self) -> dict:
        return {"name": self.name, "version": self.version, "kind": self.kind, "title": self.title, "params": self.params,
                **({"info": self.info} if self.info else {})}


_REGISTRY: dict[str, InferenceMethod] = {}
_LOCK = threading.Lock()
_PLUGINS_LOADED = False


def register_method(method: InferenceMethod, replace: bool = False) -> InferenceMethod:
    """Register ``method`` under ``method.name`` (ValueError if taken and not ``replace``)."""
    with _LOCK:
        if method.name in _REGISTRY and not replace and _REGISTRY[method.name] is not method:
            raise ValueError(f"method name: {method.name!r} is already registered")
        _REGISTRY[method.name] = method
    return method


def unregister_method(name: str) -> None:
    """Forget the method ``name`` (no error when unknown)."""
    with _LOCK:
        _REGISTRY.pop(name, None)


def _load_plugins() -> None:
    global _PLUGINS_LOADED
    if _PLUGINS_LOADED:
        return
    _PLUGINS_LOADED = True
    extra = [m.strip() for m in os.environ.get("TERRAINSTUDIO_INFER_PLUGINS", "").split(",") if m.strip()]
    for name in PLUGIN_MODULES + extra:
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name is not None and name.startswith(exc.name):
                continue
            log.error("inference plugin %s failed to import: %s", name, exc)
        except Exception as exc:  # a broken plugin must not break the baselines
            log.error("inference plugin %s failed to import: %s", name, exc)


def get_method(name: str) -> InferenceMethod:
    """The method registered as ``name`` (ValueError naming the known ones otherwise)."""
    _load_plugins()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"method: expected one of {sorted(_REGISTRY)}, found {name!r}") from None


def list_methods() -> list[InferenceMethod]:
    _load_plugins()
    return [(_REGISTRY[k]) for k in sorted(_REGISTRY)]
