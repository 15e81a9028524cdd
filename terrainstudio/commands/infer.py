"""``terrainstudio infer SESSION --method li|pose [--frames all|keyframes|0,5,9] [--map li]``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ._common import fail, open_workspace


def _parse_frames(s: str):
    if s in ("all", "keyframes"):
        return s
    try:
        return [int(v) for v in s.split(",") if v.strip()]
    except ValueError:
        raise typer.BadParameter(f"expected 'all', 'keyframes' or comma-separated frame indices, found {s!r}", param_hint="--frames") from None


def register(app: typer.Typer) -> None:
    @app.command("infer")
    def infer(
        session: Path = typer.Argument(..., help="session folder"),
        method: str = typer.Option(..., help="method name: li (fill gaps) | pose (solve the pose) | a registered model"),
        frames: str = typer.Option("all", help="all | keyframes | comma-separated frame indices"),
        map: Optional[str] = typer.Option(None, "--map", help="pose: the map to solve on (li | ground_truth | input | truth_support)"),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
        models: list[Path] = typer.Option([], "--models", help="a folder of checkpoints (or one checkpoint) to offer besides models/ (repeatable)"),
    ) -> None:
        """Run an inference method on a session; results are cached in SESSION/derived/infer and the
        doc 000 Table I (RMS roll, pitch, z; heightmap RMS on cells with ground truth < 0.3 m) is printed."""
        import time

        from terrainstudio.infer.jobs import cached_map_stacks, cached_poses
        from terrainstudio.infer.metrics import table_i
        from terrainstudio.workspace import WorkspaceError

        ws, sid = open_workspace(session)
        if models:
            ws.add_models(models)
        params = {"map": map} if map is not None else {}
        try:
            job = ws.submit_inference(sid, method, frames=_parse_frames(frames), params=params)
        except WorkspaceError as exc:
            fail(exc)
        ws.jobs.follow(job, bar=not quiet)
        ws.close()
        if job.status != "done":
            typer.echo(f"job {job.status}: {job.error or job.message}", err=True)
            raise typer.Exit(1)
        typer.echo(f"{job.info['method']}: done ({job.result['computed']} computed, {job.result['cached']} cached) in {time.time() - job.created_at:.1f} s")
        reader = ws.reader(sid)
        t = table_i(reader, cached_map_stacks(reader), cached_poses(reader))
        cols = t["columns"]
        typer.echo(f"doc 000 Table I form (heightmap on cells with ground truth < {t['gt_height_limit']} m):")
        typer.echo("block     error          " + "".join(f"{c:>14}" for c in cols))
        for block in ("measured", "all"):
            rows = ("roll", "pitch", "z") if block == "measured" else ("roll", "pitch", "z", "heightmap")
            for row in rows:
                unit = "[m]" if row in ("z", "heightmap") else "[rad]"
                vals = "".join(f"{'-' if t['blocks'][block][row][c] is None else format(t['blocks'][block][row][c], '.4f'):>14}" for c in cols)
                typer.echo(f"{block:<9} {row + ' ' + unit:<15}{vals}")
