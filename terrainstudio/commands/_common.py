"""What the workspace commands share: SESSION / --data-dir / --db resolution (the same default
label store ``<data-dir>/labels.sqlite`` as ``terrainstudio serve <data-dir>``) and clear errors
(exit 2, never a traceback)."""

from __future__ import annotations

from pathlib import Path

import typer

DATA_DIR_HELP = "data folder the session id is relative to, and whose labels.sqlite is the default store (default: the session's parent)"
DB_HELP = "label database (default <data-dir>/labels.sqlite, the store `terrainstudio serve <data-dir>` uses)"


def fail(exc: BaseException) -> None:
    """Print ``error: <message>`` and exit 2."""
    typer.echo(f"error: {exc}", err=True)
    raise typer.Exit(2) from None


def open_workspace(session: Path, data_dir: Path | None = None, db: Path | None = None):
    """``(workspace, session id)`` of a SESSION folder; a bad folder or an invalid session exits 2."""
    from terrainstudio.workspace import Workspace, WorkspaceError

    try:
        ws, sid = Workspace.for_session(session, data_dir=data_dir, db=db)
        ws.reader(sid)  # validates: an invalid session is an error here, not a traceback later
    except WorkspaceError as exc:
        fail(exc)
    return ws, sid
