"""``terrainstudio export-labels`` / ``import-labels`` (terrain transitions), plus the commands of
the other label areas registered from their own modules (see :data:`EXTRA_COMMAND_MODULES`)."""

from __future__ import annotations

import importlib
from pathlib import Path

import typer

# Other label areas add their commands in their own module with a ``register(app)`` function and
# list it here (one line each): e.g. the holds engineer's ``terrainstudio.labels.cli_holds``
# (holds-dataset, export-holds, import-holds).
EXTRA_COMMAND_MODULES: list[str] = [
    "terrainstudio.labels.cli_holds",
]


def _open(session: Path, data_dir: Path | None, db: Path | None):
    from terrainstudio.labels.store import LabelStore
    from terrainstudio.sessions import SessionReader

    session = Path(session).resolve()
    if not (session / "manifest.json").is_file():
        raise typer.BadParameter(f"SESSION: expected a session folder with manifest.json, found {str(session)!r}")
    root = Path(data_dir).resolve() if data_dir is not None else session.parent
    try:
        sid = session.relative_to(root).as_posix()
    except ValueError:
        raise typer.BadParameter(f"--data-dir: expected a folder containing SESSION, found {str(root)!r}") from None
    store = LabelStore(Path(db) if db is not None else root / "labels.sqlite")
    return SessionReader(session), sid, store


def register(app: typer.Typer) -> None:
    @app.command("export-labels")
    def export_labels_cmd(
        session: Path = typer.Argument(..., help="the session folder"),
        fmt: list[str] = typer.Option(["all"], "--format", "-f", help="csv | json | npy | png | all (repeatable)"),
        out: Path | None = typer.Option(None, "--out", "-o", help="output folder (default <session>/derived/labels)"),
        data_dir: Path | None = typer.Option(None, "--data-dir", help="data folder of the label store (default: the session's parent)"),
        db: Path | None = typer.Option(None, "--db", help="label database (default <data-dir>/labels.sqlite)"),
        radius: float = typer.Option(0.1, "--radius", help="foothold circle radius (m) for png"),
    ) -> None:
        """Export a session's terrain labels: transitions CSV / JSON, per-frame .npy, per-image PNG masks."""
        from terrainstudio.labels.export import export_labels
        from terrainstudio.labels.propagate import PropagationConfig
        from terrainstudio.labels.store import LabelError

        reader, sid, store = _open(session, data_dir, db)
        try:
            written = export_labels(reader, sid, store, out, formats=fmt, propagation_config=PropagationConfig(radius=radius))
        except (LabelError, ValueError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None
        for k, paths in written.items():
            for p in paths:
                typer.echo(f"{k}: {p}")

    @app.command("import-labels")
    def import_labels_cmd(
        session: Path = typer.Argument(..., help="the session folder"),
        file: Path = typer.Argument(..., help="a transitions CSV (columns t_start and class or class_id)"),
        data_dir: Path | None = typer.Option(None, "--data-dir", help="data folder of the label store (default: the session's parent)"),
        db: Path | None = typer.Option(None, "--db", help="label database (default <data-dir>/labels.sqlite)"),
        any_session: bool = typer.Option(False, "--any-session", help="accept rows whose session column names another session"),
    ) -> None:
        """Replace a session's transitions by those of a CSV (one undoable edit)."""
        from terrainstudio.labels.export import import_labels
        from terrainstudio.labels.store import LabelError

        reader, sid, store = _open(session, data_dir, db)
        try:
            tr = import_labels(reader, sid, store, file, check_session=not any_session)
        except (LabelError, ValueError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None
        typer.echo(f"imported {len(tr)} transitions into {sid} (version {store.version(sid)})")

    for name in EXTRA_COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:  # that area has not landed its commands yet
            if exc.name is not None and name.startswith(exc.name):
                continue
            raise
        mod.register(app)
