"""Session format v1: writer, lazy reader, validation; importers and simulator below.

    >>> from terrainstudio.sessions import SessionReader, SessionWriter, validate_session
"""

from .errors import Problem, SessionError
from .format import SCHEMA_VERSION
from .reader import CameraInfo, Frame, SessionReader
from .validate import find_sessions, is_session_dir, validate_session
from .writer import SessionWriter

__all__ = [
    "SCHEMA_VERSION",
    "SessionWriter",
    "SessionReader",
    "Frame",
    "CameraInfo",
    "validate_session",
    "find_sessions",
    "is_session_dir",
    "Problem",
    "SessionError",
]
