"""Typed errors of the service layer. The server maps each class to one HTTP status in one table
(:data:`terrainstudio.server.errors.STATUS`); the CLI prints their message. Nothing here imports
FastAPI.
"""

from __future__ import annotations

__all__ = [
    "WorkspaceError",
    "InvalidRequest",
    "InvalidSessionId",
    "NotFound",
    "SessionNotFound",
    "JobNotFound",
    "SessionLoadFailed",
    "Conflict",
    "Unavailable",
    "TooMany",
]


class WorkspaceError(Exception):
    """Base of every error the service layer raises on purpose."""


class InvalidRequest(WorkspaceError, ValueError):
    """A request whose values are well-formed but not acceptable (HTTP 422)."""


class InvalidSessionId(WorkspaceError, ValueError):
    """A session id that is malformed or tries to leave the data folder (HTTP 400)."""


class NotFound(WorkspaceError, LookupError):
    """Something a request names does not exist (HTTP 404)."""


class SessionNotFound(NotFound):
    """No session folder of that id (HTTP 404)."""


class JobNotFound(NotFound):
    """No job of that id (HTTP 404)."""


class SessionLoadFailed(WorkspaceError, RuntimeError):
    """The folder exists but is not a valid session (HTTP 422); ``problems`` lists why."""

    def __init__(self, session_id: str, message: str, problems: list[dict] | None = None):
        super().__init__(f"session {session_id!r} failed to load: {message}")
        self.session_id = session_id
        self.problems = problems or []


class Conflict(WorkspaceError):
    """The request conflicts with work in progress (e.g. a recording of the session is already being
    written) (HTTP 409)."""


class Unavailable(WorkspaceError):
    """A part the request needs is not available in this workspace (HTTP 503)."""


class TooMany(WorkspaceError):
    """A request over a bound on live resources (e.g. tabs per client) (HTTP 429)."""
