"""What the workspace commands share: SESSION / --data-dir / --db resolution (the same default
label store ``<data-dir>/labels.sqlite`` as ``terrainstudio serve <data-dir>``), clear errors
(exit 2, never a traceback) and the frame of the ``evaluate`` commands (:func:`run_evaluation`)."""

from __future__ import annotations

from pathlib import Path
from typing import List

import typer
from typing_extensions import Annotated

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


# ---------------------------------------------------------------- the `evaluate` commands
#: The options every ``terrainstudio evaluate TASK`` command takes, defined once.
ModelFolders = Annotated[List[Path], typer.Argument(help="checkpoint folders, or folders of them (e.g. models/)")]
DataFolders = Annotated[List[Path], typer.Option("--data", help="held-out session folder or folder of sessions (repeatable)")]
AsJson = Annotated[bool, typer.Option("--json", help="print the result as JSON")]


def run_evaluation(evaluate, data, as_json: bool, format_text, record=None, to_json=None, code: int = 2,
                   errors=(ValueError, FileNotFoundError)):
    """What an ``evaluate`` command does around its task's evaluation: ``res = evaluate(sessions)``
    on the ``--data`` sessions (a folder of sessions counts as each of them), then
    ``record(res, sessions)`` (``--write-card``); bad input (``errors``) prints one ``error:`` line
    and exits ``code``; prints ``to_json(res)`` as JSON with ``--json``, else ``format_text(res)``."""
    import json

    from terrainstudio.core.folders import expand_folders

    try:
        sessions = expand_folders(data, "manifest.json", "session", option="--data ")
        res = evaluate(sessions)
        if record is not None:
            record(res, sessions)
    except errors as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code) from None
    text = json.dumps(to_json(res) if to_json else res, indent=1) if as_json else format_text(res)
    typer.echo(text, nl=not text.endswith("\n"))
    return res
