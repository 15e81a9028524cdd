"""A small tf buffer: static and time-stamped transforms, chained lookups with interpolation."""

from __future__ import annotations

from collections import deque

import numpy as np

from .geometry import interpolate_transforms, invert

__all__ = ["TfBuffer"]


class TfBuffer:
    """Transforms ``T_parent_child`` from ``/tf_static`` (time-less) and ``/tf`` (time-stamped).

    ``lookup(target, source, t_ns)`` returns ``T_target_source`` (maps ``source`` points into
    ``target``) by walking the frame graph in either direction; dynamic edges are interpolated at
    the query times (linear / slerp, clamped at the ends).
    """

    def __init__(self) -> None:
        self.static: dict[tuple[str, str], np.ndarray] = {}
        self._dyn_t: dict[tuple[str, str], list[int]] = {}
        self._dyn_T: dict[tuple[str, str], list[np.ndarray]] = {}
        self._frozen: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}

    def add(self, parent: str, child: str, T: np.ndarray, t_ns: int | None) -> None:
        key = (parent, child)
        if t_ns is None:
            self.static[key] = np.asarray(T, float)
        else:
            self._dyn_t.setdefault(key, []).append(int(t_ns))
            self._dyn_T.setdefault(key, []).append(np.asarray(T, float))
            self._frozen.pop(key, None)

    def _dynamic(self, key) -> tuple[np.ndarray, np.ndarray]:
        if key not in self._frozen:
            t = np.asarray(self._dyn_t[key], np.int64)
            T = np.stack(self._dyn_T[key])
            order = np.argsort(t, kind="stable")
            self._frozen[key] = (t[order], T[order])
        return self._frozen[key]

    @property
    def frames(self) -> set[str]:
        s: set[str] = set()
        for a, b in list(self.static) + list(self._dyn_t):
            s.update((a, b))
        return s

    def edges(self) -> list[tuple[str, str, bool]]:
        """``(parent, child, is_static)`` of every known edge."""
        return [(a, b, True) for a, b in self.static] + [(a, b, False) for a, b in self._dyn_t]

    def path(self, target: str, source: str) -> list[tuple[str, str, bool]] | None:
        """Edges ``(parent, child, forward)`` from ``target`` down to ``source``; None if unconnected."""
        if target == source:
            return []
        adj: dict[str, list[tuple[str, str, str, bool]]] = {}
        for a, b, _ in self.edges():
            adj.setdefault(a, []).append((b, a, b, True))  # walk parent -> child: T_a_b
            adj.setdefault(b, []).append((a, a, b, False))  # walk child -> parent: inverse
        prev: dict[str, tuple[str, tuple[str, str, bool]]] = {}
        q = deque([target])
        seen = {target}
        while q:
            u = q.popleft()
            for v, a, b, fwd in adj.get(u, []):
                if v in seen:
                    continue
                seen.add(v)
                prev[v] = (u, (a, b, fwd))
                if v == source:
                    out = []
                    w = v
                    while w != target:
                        u2, e = prev[w]
                        out.append(e)
                        w = u2
                    return out[::-1]
                q.append(v)
        return None

    def dynamic_times(self, target: str, source: str) -> np.ndarray:
        """Union of the sample times of the dynamic edges between two frames (sorted, unique)."""
        p = self.path(target, source) or []
        ts = [self._dynamic((a, b))[0] for a, b, _ in p if (a, b) in self._dyn_t]
        return np.unique(np.concatenate(ts)) if ts else np.zeros(0, np.int64)

    def lookup(self, target: str, source: str, t_ns) -> np.ndarray | None:
        """``T_target_source`` at times ``t_ns (Q,)`` -> ``(Q, 4, 4)``, or None if unconnected."""
        tq = np.atleast_1d(np.asarray(t_ns, np.int64))
        p = self.path(target, source)
        if p is None:
            return None
        out = np.broadcast_to(np.eye(4), (len(tq), 4, 4)).copy()
        for a, b, fwd in p:
            if (a, b) in self.static and (a, b) not in self._dyn_t:
                E = np.broadcast_to(self.static[(a, b)], (len(tq), 4, 4))
            else:
                t, T = self._dynamic((a, b))
                E = interpolate_transforms(t, T, tq)
            out = out @ (E if fwd else invert(E))
        return out
