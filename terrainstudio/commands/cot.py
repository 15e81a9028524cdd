"""``terrainstudio train cot``, ``terrainstudio evaluate cot`` and ``terrainstudio cot-map`` (doc 003, docs/COT.md).

Bad input (a session without power or velocity, a missing aerial scan, a folder that is not a
checkpoint) prints one ``error:`` line and exits with code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from terrainstudio.commands._common import AsJson, DataFolders, ModelFolders, run_evaluation
from terrainstudio.commands.train import _sessions, train_app
from terrainstudio.learn.cli_eval import evaluate_app

__all__ = ["register"]


@train_app.command("cot")
def train_cot_cmd(
    data: List[Path] = typer.Option(..., "--data", help="training session folder or folder of sessions (seeds >= 100)"),
    out: Path = typer.Option(..., "--out", help="checkpoint folder to write, e.g. models/cot"),
    learners: Optional[str] = typer.Option(None, "--learners", help="comma list of hoeffding, igmn, tree, svr (default all)"),
    feature_sets: Optional[str] = typer.Option(None, "--feature-sets", help="comma list of COLOUR/GEOMETRY, e.g. RGB-M/Shape,Lab-M/None (default all 24)"),
    store: Optional[Path] = typer.Option(None, "--store", help="feature store file (default <data folder>/cot_features.sqlite)"),
    max_pairs: int = typer.Option(10, "--max-pairs", help="paired features learned per stride"),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """Train every Table I learner online as the runs replay (delayed pairing through the feature store)."""
    from terrainstudio.learn.cot.signal import CotSignalError
    from terrainstudio.learn.cot.train import CotTrainConfig, train_cot

    try:
        sessions = _sessions(data)
        cfg = CotTrainConfig(seed=seed, max_pairs=max_pairs)
        if learners:
            cfg.learners = [s.strip() for s in learners.split(",") if s.strip()]
        if feature_sets:
            cfg.feature_sets = [tuple(s.strip().split("/")) for s in feature_sets.split(",") if s.strip()]
        path = train_cot(sessions, out, cfg, store_path=store,
                         progress=lambda stage, done, total: typer.echo(f"  {stage} {done}/{total}", err=True) if done == total or done == 0 else None)
    except (CotSignalError, ValueError, FileNotFoundError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    typer.echo(f"wrote {path}")


@evaluate_app.command("cot")
def evaluate_cot_cmd(
    models: ModelFolders,
    data: DataFolders,
    as_json: AsJson = False,
    max_pairs: int = typer.Option(10, "--max-pairs", help="aerial features per stride"),
    write_card: bool = typer.Option(False, "--write-card", help="store each model's table in its card (the CoT map's default learner is the best)"),
) -> None:
    """Doc 003 Table I: mean and variance of |CoT error| per learner and feature set, from the aerial
    scan beside each held-out session (<name>_aerial.laz)."""
    from terrainstudio.learn.cot.evaluate import evaluate_cot, format_table, record_table
    from terrainstudio.learn.cot.signal import CotSignalError

    def record(res, sessions):
        if write_card:
            for mp, r in zip(models, res["models"]):
                record_table(mp, r, res["sessions"])

    run_evaluation(lambda sessions: evaluate_cot(models, sessions, max_pairs=max_pairs, progress=lambda m: typer.echo(f"  {m}", err=True)),
                   data, as_json, format_table, record=record, errors=(CotSignalError, ValueError, FileNotFoundError))


def register(app: typer.Typer) -> None:
    """Add ``cot-map`` (``train cot`` / ``evaluate cot`` join the existing groups on import)."""

    @app.command("cot-map")
    def cot_map_cmd(
        session: Path = typer.Argument(..., help="the robot's run (its measured CoT is drawn on the map)"),
        aerial: Optional[Path] = typer.Option(None, "--aerial", help="coloured LAS / LAZ scan, or a session imported from one (default <session>_aerial.laz)"),
        model: Path = typer.Option(Path("models/cot"), "--model", help="CoT checkpoint"),
        learner: Optional[str] = typer.Option(None, "--learner", help="LEARNER/COLOUR/GEOMETRY (default: the model's best on held-out runs)"),
        resolution: float = typer.Option(0.5, "--resolution", help="map cell size (m)"),
    ) -> None:
        """Predict a CoT map of the whole aerial scan; writes <session>/derived/cot/map.npz (a
        ``cot_map`` job of the workspace, its progress as a bar; a stored map of the same inputs is reused)."""
        from terrainstudio.workspace.cot import submit_cot_map
        from terrainstudio.workspace.errors import WorkspaceError

        from ._common import fail, open_workspace

        ws, sid = open_workspace(session)
        try:
            job = ws.jobs.follow(submit_cot_map(ws, sid, aerial=aerial, model=model, learner=learner, resolution=resolution))
        except WorkspaceError as e:
            fail(e)
        finally:
            ws.close()
        if job.status != "done":
            fail(job.error or job.status)
        res = job.result
        typer.echo(f"wrote {Path(session) / res['path']} ({res['shape'][0]} x {res['shape'][1]} cells of {res['resolution']} m, "
                   f"learner {res['learner']}, {res['seconds']:.1f} s{', stored map reused' if res['cached'] else ''})")
