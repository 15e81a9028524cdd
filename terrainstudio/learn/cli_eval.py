"""``terrainstudio evaluate support MODEL... --data DIR... [--json] [--markdown] [--keyframes all|N]``."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

__all__ = ["register", "evaluate_app"]

evaluate_app = typer.Typer(name="evaluate", help="Evaluate learned models against the doc 000 baselines.",
                           no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)


@evaluate_app.command("support")
def support_cmd(
    models: Optional[List[Path]] = typer.Argument(None, help="checkpoint folders, or folders of them (e.g. models/); none: li only"),
    data: List[Path] = typer.Option(..., "--data", help="session folder or folder of sessions (repeatable)"),
    as_json: bool = typer.Option(False, "--json", help="print the result as JSON (RMS in rad and m)"),
    markdown: bool = typer.Option(False, "--markdown", help="print the tables as one markdown table"),
    keyframes: str = typer.Option("all", "--keyframes", help="all | N evenly spaced keyframes per session"),
    terrain: str = typer.Option("auto", "--terrain", help="auto | rigid | flexible (auto: flexible where vegetation lies above the true support)"),
    no_li: bool = typer.Option(False, "--no-li", help="leave out the li baseline column"),
    oracles: bool = typer.Option(False, "--oracles", help="add reference columns: the pose on the dense ground truth and on the true support"),
    device: str = typer.Option("cpu", "--device", help="where the networks run (cpu, cuda, cuda:1)"),
    tol: float = typer.Option(1e-3, "--tol", help="pose solver tolerance (m)"),
) -> None:
    """Doc 000 Tables I (rigid runs) and II (flexible runs) side by side for li and every model:
    RMS roll, pitch, z of the pose solved on each predicted map against the true pose, on
    "measured" and "all" keyframes, and heightmap RMS on cells below 0.3 m (against the true
    support layer on flexible runs)."""
    import json

    from terrainstudio.learn.support.evaluate import evaluate_support, format_markdown, format_text

    if keyframes != "all":
        try:
            k = int(keyframes)
            if k <= 0:
                raise ValueError
        except ValueError:
            typer.echo(f"error: --keyframes: expected 'all' or a positive number, found {keyframes!r}", err=True)
            raise typer.Exit(2)
    else:
        k = "all"
    if as_json and markdown:
        typer.echo("error: --json and --markdown: pick one", err=True)
        raise typer.Exit(2)
    try:
        res = evaluate_support(models or [], data, keyframes=k, include_li=not no_li, tol=tol, terrain=terrain,
                               device=device, oracles=oracles, progress=lambda m: typer.echo(f"  {m}", err=True))
    except (ValueError, FileNotFoundError, NotADirectoryError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1)
    if as_json:
        typer.echo(json.dumps(res, indent=1))
    elif markdown:
        typer.echo(format_markdown(res), nl=False)
    else:
        typer.echo(format_text(res), nl=False)


def register(app: typer.Typer) -> None:
    """Add ``evaluate support`` to the ``terrainstudio`` app."""
    app.add_typer(evaluate_app, name="evaluate")
