"""The ``terrainstudio`` command.

Each area of the package contributes its commands through a ``register(app)`` function in its own
``cli`` module (listed in :data:`COMMAND_MODULES`), so this file stays small and imports nothing
heavy: commands import torch / open3d / viser only when they run.
"""

from __future__ import annotations

import importlib

import typer

COMMAND_MODULES = [
    "terrainstudio.server.cli",  # serve
    "terrainstudio.sessions.cli",  # validate, info
    "terrainstudio.sessions.simulate.cli",  # simulate
    "terrainstudio.sessions.importers.cli",  # import bag | clouds | dem | inspect
    "terrainstudio.commands.labels",  # export-labels, import-labels
    "terrainstudio.commands.holds",  # holds-dataset, export-holds, import-holds
    "terrainstudio.commands.rerun",  # log-rerun
    "terrainstudio.commands.infer",  # infer
    "terrainstudio.commands.train",  # train support, train pose-regressor
    "terrainstudio.learn.cli_eval",  # evaluate support
    "terrainstudio.commands.holds_model",  # train holds, evaluate holds, plan-holds
    "terrainstudio.commands.attitude",  # train attitude, evaluate attitude
    "terrainstudio.commands.cot",  # train cot, evaluate cot, cot-map
    "terrainstudio.commands.terrain",  # train terrain, evaluate terrain
]

app = typer.Typer(
    name="terrainstudio",
    help="TerrainStudio: replay, label, infer and inspect recorded robot-terrain interaction runs.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root() -> None:
    """TerrainStudio: replay, label, infer and inspect recorded robot-terrain interaction runs."""


@app.command("version")
def version() -> None:
    """Print the TerrainStudio version."""
    from terrainstudio import __version__

    typer.echo(__version__)


def _register_all() -> None:
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:  # an area that has no commands yet
            if exc.name is not None and name.startswith(exc.name):
                continue
            raise
        mod.register(app)


_register_all()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
