"""``terrainstudio export-labels`` / ``import-labels`` (terrain transitions)."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import DATA_DIR_HELP, DB_HELP, fail, open_workspace


def register(app: typer.Typer) -> None:
    @app.command("export-labels")
    def export_labels_cmd(
        session: Path = typer.Argument(..., help="the session folder"),
        fmt: list[str] = typer.Option(["all"], "--format", "-f", help="csv | json | npy | png | all (repeatable)"),
        out: Path | None = typer.Option(None, "--out", "-o", help="output folder (default <session>/derived/labels)"),
        data_dir: Path | None = typer.Option(None, "--data-dir", help=DATA_DIR_HELP),
        db: Path | None = typer.Option(None, "--db", help=DB_HELP),
        radius: float = typer.Option(0.1, "--radius", help="foothold circle radius (m) for png"),
    ) -> None:
        """Export a session's terrain labels: transitions CSV / JSON, per-frame .npy, per-image PNG masks.
        A missing label store is an error (exit 2), not an empty export."""
        from terrainstudio.labels.store import LabelError
        from terrainstudio.workspace import WorkspaceError

        ws, sid = open_workspace(session, data_dir, db)
        try:
            written = ws.export_labels(sid, fmt, out, radius=radius)
        except (LabelError, WorkspaceError, ValueError) as exc:
            fail(exc)
        for k, paths in written.items():
            for p in paths:
                typer.echo(f"{k}: {p}")

    @app.command("import-labels")
    def import_labels_cmd(
        session: Path = typer.Argument(..., help="the session folder"),
        file: Path = typer.Argument(..., help="a transitions CSV (columns t_start and class or class_id)"),
        data_dir: Path | None = typer.Option(None, "--data-dir", help=DATA_DIR_HELP),
        db: Path | None = typer.Option(None, "--db", help=DB_HELP),
        any_session: bool = typer.Option(False, "--any-session", help="accept rows whose session column names another session"),
        replace_with_empty: bool = typer.Option(False, "--replace-with-empty", help="accept a file without transitions (deletes every transition)"),
    ) -> None:
        """Replace a session's transitions by those of a CSV (one undoable edit). Refused (exit 2): a
        file without transitions (unless --replace-with-empty), negative times, a class that
        disagrees with its class_id."""
        from terrainstudio.labels.store import LabelError
        from terrainstudio.workspace import WorkspaceError

        ws, sid = open_workspace(session, data_dir, db)
        try:
            tr = ws.import_labels(sid, file, check_session=not any_session, replace_with_empty=replace_with_empty)
        except (LabelError, WorkspaceError, ValueError) as exc:
            fail(exc)
        typer.echo(f"imported {len(tr)} transitions into {sid} (version {ws.label_store.version(sid)})")
