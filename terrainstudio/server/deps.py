"""What routes receive through ``Depends``.

    from terrainstudio.server.deps import State, check_frame

    @router.get("/api/sessions/{session_id}/something")
    def something(session_id: str, st: State):
        reader = st.reader(session_id)     # typed errors -> 400 / 404 / 422 (server.errors)
        ...
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException
from starlette.requests import HTTPConnection

from .state import ServerState

__all__ = ["get_state", "State", "check_frame"]


def get_state(conn: HTTPConnection) -> ServerState:
    """The app's :class:`ServerState` (set once by ``create_app``), for requests and WebSockets."""
    return conn.app.state.ts


State = Annotated[ServerState, Depends(get_state)]


def check_frame(reader, frame: int, name: str = "frame") -> int:
    """``frame`` if it is a valid frame index of ``reader``, else HTTP 404 naming the range."""
    n = int(reader.n_frames)
    if not (0 <= int(frame) < n):
        raise HTTPException(404, f"{name}: expected a frame index in [0, {n - 1}], found {frame}")
    return int(frame)
