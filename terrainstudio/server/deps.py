"""Helpers every router uses (also the ones of the labels, holds and rerun areas).

    from terrainstudio.server.deps import get_state, get_reader, check_frame

    @router.get("/api/sessions/{session_id}/something")
    def something(session_id: str, request: Request):
        reader = get_reader(request, session_id)     # 400 / 404 / 422 as JSON
        ...
"""

from __future__ import annotations

from fastapi import HTTPException, Request

from .state import AppState

__all__ = ["get_state", "get_reader", "check_frame"]


def get_state(request: Request) -> AppState:
    """``request.app.state.ts``."""
    return request.app.state.ts


def get_reader(request: Request, session_id: str):
    """The SessionReader of ``session_id`` (errors become 400 / 404 / 422 JSON responses)."""
    return get_state(request).sessions.get(session_id)


def check_frame(reader, frame: int, name: str = "frame") -> int:
    """``frame`` if it is a valid frame index of ``reader``, else HTTP 404 naming the range."""
    n = int(reader.n_frames)
    if not (0 <= int(frame) < n):
        raise HTTPException(404, f"{name}: expected a frame index in [0, {n - 1}], found {frame}")
    return int(frame)
