"""``terrainstudio train attitude`` and ``terrainstudio evaluate attitude`` (doc 002, docs/ATTITUDE.md).

Bad input (a missing folder, a session of another robot, a checkpoint that is not an attitude
model) prints one ``error:`` line and exits with code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from terrainstudio.commands.train import _sessions, train_app
from terrainstudio.learn.cli_eval import evaluate_app

__all__ = ["register"]


def _fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


@train_app.command("attitude")
def train_attitude_cmd(
    data: List[Path] = typer.Option(..., "--data", help="session folder or folder of sessions of the tracked robot (repeatable)"),
    out: Path = typer.Option(..., "--out", help="checkpoint folder to write, e.g. models/attitude"),
    methods: str = typer.Option("linear,pwc,gp", "--methods", help="comma-separated: linear, pwc, gp"),
    linear_features: int = typer.Option(28, "--linear-features", help="most features Alg. 1 picks for linear (doc 002: 28)"),
    pwc_pitch: int = typer.Option(60, "--pwc-features-pitch", help="most features for PWC pitch (doc 002: 60)"),
    pwc_roll: int = typer.Option(15, "--pwc-features-roll", help="most features for PWC roll (doc 002: 15)"),
    gp_features: int = typer.Option(16, "--gp-features", help="Haar inputs of the GP (the linear selections' first ones)"),
    gp_subset: int = typer.Option(400, "--gp-subset", help="training samples of the exact GP (a seeded random subset; docs/ATTITUDE.md)"),
    gp_restarts: int = typer.Option(0, "--gp-restarts", help="extra L-BFGS restarts of the GP's likelihood"),
    selection_samples: int = typer.Option(3000, "--selection-samples", help="Alg. 1 scores candidates on a seeded random subset of this many samples (0: all)"),
    pwc_eps: float = typer.Option(1.0, "--pwc-eps", help="ridge term of the PWC's eq. 3.9 (times 1 / var(y)), in its fit and in Alg. 1's scoring"),
    seed: int = typer.Option(0, "--seed"),
    threads: Optional[int] = typer.Option(None, "--threads", help="BLAS / torch threads"),
) -> None:
    """Doc 002: linear, piecewise-constant and GP regression of roll and pitch from Haar features of
    the robot-centric DEM (trained on prediction distance 0, Alg. 2)."""
    import json
    import os

    if threads:
        for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[k] = str(threads)
        try:
            from threadpoolctl import threadpool_limits

            threadpool_limits(threads)
        except ImportError:
            pass
    from terrainstudio.learn.attitude.train import AttitudeTrainOptions, train_attitude
    from terrainstudio.learn.checkpoint import data_entry

    try:
        sessions = _sessions(data)
        opts = AttitudeTrainOptions(linear_features=linear_features, pwc_features_pitch=pwc_pitch, pwc_features_roll=pwc_roll,
                                    gp_features=gp_features, gp_subset=gp_subset, gp_restarts=gp_restarts, seed=seed,
                                    selection_samples=selection_samples or None, pwc_eps=pwc_eps,
                                    methods=tuple(m.strip() for m in methods.split(",") if m.strip()))
        model = train_attitude(sessions, opts, progress=lambda m: typer.echo(f"  {m}", err=True))
    except ValueError as e:
        _fail(str(e))
    model.save(out, data=[data_entry(s, "train") for s in sessions], train_time_s=model.info["train_time_s"])
    typer.echo(json.dumps({"out": str(out), "n_samples": model.info["n_samples"], "train_time_s": round(model.info["train_time_s"], 1)}))


@evaluate_app.command("attitude")
def evaluate_attitude_cmd(
    models: Optional[List[Path]] = typer.Argument(None, help="attitude checkpoints, or folders of them (e.g. models/)"),
    data: List[Path] = typer.Option(..., "--data", help="held-out session folder or folder of sessions (repeatable)"),
    distances: str = typer.Option("0,10,20,30,40", "--distances", help="prediction distances in cm (multiples of 10, at most 70)"),
    as_json: bool = typer.Option(False, "--json", help="print the result as JSON"),
    no_physics: bool = typer.Option(False, "--no-physics", help="leave out the pose-solver column"),
    write_card: bool = typer.Option(False, "--write-card", help="store the table in each model's card (metrics.table_5_1, or "
                                    "table_5_1_common_frames with --common-frames) and its README"),
    common_frames: bool = typer.Option(False, "--common-frames", help="score every distance on the same frames (those with a "
                                       "sample at every distance) instead of each distance's own samples"),
) -> None:
    """Doc 002 Table 5.1: RMS pitch and roll errors [deg] per method and prediction distance, with the
    first-principle pose solver on the same DEM as the physics reference column."""
    import json

    from terrainstudio.learn.attitude.evaluate import evaluate_attitude, format_table

    try:
        cm = [int(v) for v in distances.split(",") if v.strip()]
    except ValueError:
        _fail(f"--distances: expected comma-separated centimetres, found {distances!r}")
    if not cm or any(v % 10 or not 0 <= v <= 70 for v in cm):
        _fail(f"--distances: expected multiples of 10 cm in 0..70, found {distances!r}")
    try:
        sessions = _sessions(data)
        res = evaluate_attitude(models or [], sessions, [v // 10 for v in cm], physics=not no_physics,
                                progress=lambda m: typer.echo(f"  {m}", err=True), common_frames=common_frames)
    except ValueError as e:
        _fail(str(e))
    typer.echo(json.dumps(res, indent=1) if as_json else format_table(res), nl=as_json)
    if write_card:
        from terrainstudio.learn.attitude.evaluate import find_models, table_markdown
        from terrainstudio.learn.checkpoint import read_card
        from terrainstudio.learn.checkpoint import write_card as _write

        for p in find_models(models or []):
            card = read_card(p)
            card.metrics["table_5_1_common_frames" if common_frames else "table_5_1"] = res
            _write(p, card)
            readme = p / "README.md"  # the card's README also shows the tables
            text = readme.read_text().rstrip("\n")
            for key, title in (("table_5_1", "Table 5.1 (doc 002), as measured"),
                               ("table_5_1_common_frames", "Table 5.1 on the same frames at every distance, as measured")):
                if isinstance(card.metrics.get(key), dict):
                    text += f"\n\n## {title}\n\n" + table_markdown(card.metrics[key])
            readme.write_text(text + "\n")


def log_attitude_cmd(
    session: Path = typer.Argument(..., help="session folder (tracked robot)"),
    out: Path = typer.Option(..., "--out", help="the .rrd file to write"),
    model: Optional[str] = typer.Option(None, "--model", help="attitude checkpoint name (default: the first in models/)"),
    distance_cm: int = typer.Option(30, "--distance-cm", help="prediction distance (multiple of 10, 0..70)"),
    every: int = typer.Option(10, "--every", help="mode advice every N frames"),
    pitch_limit: float = typer.Option(45.0, "--pitch-limit"),
    roll_limit: float = typer.Option(35.0, "--roll-limit"),
) -> None:
    """Doc 002 in rerun: measured and predicted attitude ahead, the danger flag and the mode advisor."""
    from terrainstudio.viz.attitude import log_attitude_rerun
    from terrainstudio.workspace import Workspace
    from terrainstudio.workspace.attitude import attitude_advice, attitude_series
    from terrainstudio.workspace.errors import WorkspaceError

    if every < 1:
        _fail(f"--every: expected a positive number of frames, found {every}")
    try:
        ws, sid = Workspace.for_session(session)
        kw = dict(model=model, distance_cm=distance_cm, pitch_limit_deg=pitch_limit, roll_limit_deg=roll_limit)
        series = attitude_series(ws, sid, **kw)
        advice = [attitude_advice(ws, sid, int(f), physics=False, **kw) for f in series["frame"][::every]]
    except (WorkspaceError, ValueError) as e:
        _fail(str(e))
    log_attitude_rerun(series, advice, out)
    typer.echo(f"wrote {out}: {len(series['frame'])} predicted frames, {len(advice)} advised, {len(series['danger'])} danger interval(s)")


def register(app: typer.Typer) -> None:
    """``train attitude`` / ``evaluate attitude`` join the groups their modules register; ``log-attitude``."""
    app.command("log-attitude")(log_attitude_cmd)
