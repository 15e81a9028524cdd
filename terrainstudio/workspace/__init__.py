"""The service layer under both front doors (CLI and HTTP API): :class:`Workspace` (a data folder
with its session catalogue, label and hold stores, inference results) and its one
:class:`JobService`. Nothing here imports FastAPI.

    >>> from terrainstudio.workspace import Workspace
    >>> ws = Workspace("sample_data")                    # doctest: +SKIP
"""

from .catalogue import SessionCatalogue, resolve_session_id, session_id_for
from .errors import (
    Conflict,
    InvalidRequest,
    InvalidSessionId,
    JobNotFound,
    NotFound,
    SessionLoadFailed,
    SessionNotFound,
    Unavailable,
    WorkspaceError,
)
from .jobs import JOB_STATUSES, Cancelled, Job, JobContext, JobKind, JobService
from .workspace import DEFAULT_DB_NAME, Workspace

__all__ = [
    "Workspace", "DEFAULT_DB_NAME", "SessionCatalogue", "resolve_session_id", "session_id_for",
    "JobService", "JobKind", "JobContext", "Job", "JOB_STATUSES", "Cancelled",
    "WorkspaceError", "InvalidRequest", "InvalidSessionId", "NotFound", "SessionNotFound", "JobNotFound",
    "SessionLoadFailed", "Conflict", "Unavailable",
]
