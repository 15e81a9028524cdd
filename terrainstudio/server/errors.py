"""The one table from typed errors to HTTP statuses (most specific class first). Routes raise the
domain's typed errors (:mod:`terrainstudio.workspace.errors`, the label store's) and never match
error text; what is not in the table is a 500 with the error named."""

from __future__ import annotations

from terrainstudio.labels.store import ConflictError, LabelError
from terrainstudio.sessions.errors import SessionError
from terrainstudio.workspace.errors import (
    Conflict,
    InvalidRequest,
    InvalidSessionId,
    NotFound,
    SessionLoadFailed,
    TooMany,
    Unavailable,
)

__all__ = ["STATUS", "status_for"]

STATUS: list[tuple[type[BaseException], int]] = [
    (InvalidSessionId, 400),
    (NotFound, 404),  # SessionNotFound, JobNotFound
    (SessionLoadFailed, 422),
    (SessionError, 422),
    (InvalidRequest, 422),
    (ConflictError, 409),  # a label edit made on a stale version
    (LabelError, 400),
    (Conflict, 409),
    (Unavailable, 503),
    (TooMany, 429),
]


def status_for(exc: BaseException) -> int | None:
    """The HTTP status of ``exc`` by the table (None when it is not a known error)."""
    for cls, status in STATUS:
        if isinstance(exc, cls):
            return status
    return None
