"""The server's typed state: one :class:`ServerState` built in full by
:func:`~terrainstudio.server.app.create_app` and handed to every route through ``Depends``
(:data:`terrainstudio.server.deps.State`). The domain work is the :class:`~terrainstudio.workspace.Workspace`'s;
this adds what only a server has (the token, the 3D viewer manager).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from terrainstudio.workspace import Workspace

if TYPE_CHECKING:  # pragma: no cover
    from .viewer import ViewerManager

__all__ = ["ServerState"]


@dataclass
class ServerState:
    """What every route shares.

    Attributes:
        workspace: the data folder's :class:`~terrainstudio.workspace.Workspace` (sessions, stores, jobs).
        token: the access token, or None when none is required.
        viz: the :class:`~terrainstudio.server.viewer.ViewerManager` (None without viser: 3D routes answer 503).
        started_at: unix time the app was created.
    """

    workspace: Workspace
    token: str | None = None
    viz: "ViewerManager | None" = None
    started_at: float = field(default_factory=time.time)

    @property
    def sessions(self):
        """The workspace's :class:`~terrainstudio.workspace.SessionCatalogue`."""
        return self.workspace.sessions

    @property
    def jobs(self):
        """The workspace's one :class:`~terrainstudio.workspace.JobService`."""
        return self.workspace.jobs

    def reader(self, session_id: str):
        return self.workspace.reader(session_id)

    def canonical_id(self, session_id: str) -> str:
        return self.workspace.canonical_id(session_id)

    def broadcast(self, session_id: str, event: dict) -> int:
        """Push ``event`` to every tab open on ``session_id`` over its event WebSocket (label and hold
        edits reach the other tabs live); 0 without the 3D viewer (the pages then poll)."""
        return self.viz.broadcast(session_id, event) if self.viz is not None else 0
