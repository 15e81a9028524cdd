"""``terrainstudio infer SESSION --method li|pose [--frames all|keyframes|0,5,9] [--map li]``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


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
    ) -> None:
        """Run an inference method on a session; results are cached in SESSION/derived/infer and the
        doc 000 Table I (RMS roll, pitch, z; heightmap RMS on cells with ground truth < 0.3 m) is printed."""
        import time

        from terrainstudio.infer.cache import ResultCache
        from terrainstudio.infer.jobs import JobManager
        from terrainstudio.infer.metrics import table_i
        from terrainstudio.infer.registry import get_method, list_methods
        from terrainstudio.server.state import SessionCache

        session = session.resolve()
        if not session.is_dir():
            raise typer.BadParameter(f"expected a session folder, found {str(session)!r}", param_hint="SESSION")
        try:
            m = get_method(method)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--method") from None
        params = {"map": map} if map is not None else {}
        sc = SessionCache(session.parent)
        jm = JobManager(sc)
        try:
            job = jm.submit(session.name, m.name, frames=_parse_frames(frames), params=params)
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from None
        last = -1.0
        while not job.finished_event.wait(0.5):
            if job.progress - last >= 0.05:
                typer.echo(f"  {job.done}/{job.total} {job.message}", err=True)
                last = job.progress
        jm.shutdown()
        if job.status != "done":
            typer.echo(f"job {job.status}: {job.error or job.message}", err=True)
            raise typer.Exit(1)
        typer.echo(f"{m.name}: done ({job.total} computed, {job.cached} cached) in {time.time() - job.created_at:.1f} s")
        reader = sc.get(session.name)
        cache = ResultCache(reader)
        maps = {}
        for mm in list_methods():
            if mm.kind == "map":
                got = cache.load_maps(mm, mm.resolve_params(None))
                if got is not None:
                    maps[mm.name] = got
        t = table_i(reader, maps, jm.cached_poses(reader))
        cols = t["columns"]
        typer.echo(f"doc 000 Table I form (heightmap on cells with ground truth < {t['gt_height_limit']} m):")
        typer.echo("block     error          " + "".join(f"{c:>14}" for c in cols))
        for block in ("measured", "all"):
            rows = ("roll", "pitch", "z") if block == "measured" else ("roll", "pitch", "z", "heightmap")
            for row in rows:
                unit = "[m]" if row in ("z", "heightmap") else "[rad]"
                vals = "".join(f"{'-' if t['blocks'][block][row][c] is None else format(t['blocks'][block][row][c], '.4f'):>14}" for c in cols)
                typer.echo(f"{block:<9} {row + ' ' + unit:<15}{vals}")
