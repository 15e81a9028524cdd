"""Errors raised by the importers."""

from __future__ import annotations

__all__ = ["ImporterError"]


class ImporterError(ValueError):
    """A recording or file cannot be imported; the message names the file / topic / field, the
    expected and the found. Subclasses ``ValueError`` as the team's bad-input convention asks."""
