"""Results of inference methods cached in ``<session>/derived/infer/<method>/v<version>/<params>/``.

The key is the method's name, its version and a short hash of its resolved parameters. Files
(plain ``.npy``, no pickles, written atomically through a temporary file + rename):

* map methods: ``maps.npy`` ``(K, H, W)`` float32 (NaN = unknown or not computed) and
  ``done.npy`` ``(K,)`` bool;
* pose methods: ``roll.npy``, ``pitch.npy``, ``z.npy`` (in the keyframe map's frame), ``z_world.npy``, ``max_violation.npy`` ``(N,)`` float64
  (NaN where not computed), ``converged.npy`` and ``done.npy`` ``(N,)`` bool;
* ``meta.json``: method, version, params, shape, updated_at.

Partial results (a single frame) merge into the same arrays, so a whole-run job reuses what was
already computed.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import time
from pathlib import Path

import numpy as np

__all__ = ["ResultCache", "params_key"]

POSE_FIELDS = ("roll", "pitch", "z", "z_world", "max_violation")


def params_key(params: dict) -> str:
    """Short stable hash of parameters (sorted JSON)."""
    blob = json.dumps(params, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:10]


def _save_npy(path: Path, arr: np.ndarray) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")
    with open(tmp, "wb") as f:
        np.save(f, arr, allow_pickle=False)
    os.replace(tmp, path)


def _load_npy(path: Path, mmap: bool = False) -> np.ndarray:
    return np.load(path, allow_pickle=False, mmap_mode="r" if mmap else None)


class ResultCache:
    """Read and merge cached results of one session (thread-safe per process)."""

    _locks: dict[str, threading.Lock] = {}
    _locks_guard = threading.Lock()

    def __init__(self, reader):
        self.reader = reader

    def folder(self, method, params: dict) -> Path:
        """``derived/infer/<method>/v<version>/<params key>``; the key also holds the versions of the
        methods this one depends on (a pose solved on a retrained model's maps is not reused)."""
        key_params = dict(params)
        if getattr(method, "depends_on", None):
            from .registry import get_method

            deps = {d: get_method(d).version for d in method.depends_on(params)}
            if deps and any(d != "li" for d in deps):  # li's results keep their historical key
                key_params["_depends_on_versions"] = deps
        return Path(self.reader.derived_dir) / "infer" / method.name / f"v{method.version}" / params_key(key_params)

    def _lock(self, folder: Path) -> threading.Lock:
        with self._locks_guard:
            return self._locks.setdefault(str(folder), threading.Lock())

    # ---------------------------------------------------------------- maps
    def load_maps(self, method, params: dict) -> tuple[np.ndarray, np.ndarray] | None:
        """``(maps (K, H, W), done (K,))`` or None when nothing is cached."""
        d = self.folder(method, params)
        if not (d / "done.npy").is_file():
            return None
        return _load_npy(d / "maps.npy", mmap=True), _load_npy(d / "done.npy")

    def store_maps(self, method, params: dict, indices: np.ndarray, maps: np.ndarray) -> None:
        d = self.folder(method, params)
        d.mkdir(parents=True, exist_ok=True)
        K = int(len(self.reader.keyframe_indices))
        maps = np.asarray(maps, np.float32)
        with self._lock(d):
            old = self.load_maps(method, params)
            if old is None or old[0].shape[1:] != maps.shape[1:]:
                all_maps = np.full((K,) + maps.shape[1:], np.nan, np.float32)
                done = np.zeros(K, bool)
            else:
                all_maps, done = old[0].copy(), old[1].copy()
            all_maps[indices] = maps
            done[indices] = True
            _save_npy(d / "maps.npy", all_maps)
            _save_npy(d / "done.npy", done)
            self._write_meta(d, method, params, {"kind": "map", "shape": list(all_maps.shape)})

    # ---------------------------------------------------------------- poses
    def load_poses(self, method, params: dict) -> dict | None:
        """Dict of ``(N,)`` arrays (``roll, pitch, z, max_violation, converged, done``) or None."""
        d = self.folder(method, params)
        if not (d / "done.npy").is_file():
            return None
        out = {k: _load_npy(d / f"{k}.npy") for k in POSE_FIELDS + ("converged",)}
        out["done"] = _load_npy(d / "done.npy")
        return out

    def store_poses(self, method, params: dict, indices: np.ndarray, values: dict) -> None:
        d = self.folder(method, params)
        d.mkdir(parents=True, exist_ok=True)
        N = int(self.reader.n_frames)
        with self._lock(d):
            old = self.load_poses(method, params)
            if old is None or len(old["done"]) != N:
                old = {k: np.full(N, np.nan) for k in POSE_FIELDS}
                old["converged"] = np.zeros(N, bool)
                old["done"] = np.zeros(N, bool)
            for k in POSE_FIELDS:
                old[k] = old[k].copy()
                old[k][indices] = np.asarray(values[k], float)
            old["converged"] = old["converged"].copy()
            old["converged"][indices] = np.asarray(values.get("converged", np.ones(len(indices), bool)), bool)
            old["done"] = old["done"].copy()
            old["done"][indices] = True
            for k, v in old.items():
                _save_npy(d / f"{k}.npy", v)
            self._write_meta(d, method, params, {"kind": "pose", "n_frames": N})

    def _write_meta(self, d: Path, method, params: dict, extra: dict) -> None:
        meta = {"method": method.name, "version": method.version, "params": params, "updated_at": time.time(), **extra}
        tmp = d / f".meta.json.tmp-{os.getpid()}"
        tmp.write_text(json.dumps(meta, indent=1, default=str))
        os.replace(tmp, d / "meta.json")
