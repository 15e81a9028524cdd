"""``terrainstudio train support --method r|r+p|r+kkt [--soft] --data DIR... --out models/NAME`` and
``terrainstudio train pose-regressor --data DIR... --maps MODEL --out DIR`` (g_omega of ``r+p``).

``train support`` runs as a job of kind ``train`` of the workspace's job service (the same kind a
server offers): its progress is the job's tqdm bar (epoch, batch), Ctrl-C cancels it after the
current step and keeps the checkpoint selected so far (exit 130).

Bad input (a session folder that does not exist, a session without keyframes, an init checkpoint
of another robot or with other input channels) prints one ``error:`` line and exits with code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

__all__ = ["register", "train_app"]

train_app = typer.Typer(name="train", help="Train learned models (doc 000 support terrain, ...).", no_args_is_help=True,
                        add_completion=False, pretty_exceptions_enable=False)


def _sessions(data: List[Path]) -> list[Path]:
    """Session folders: each DIR is a session (has manifest.json) or a folder of sessions."""
    from terrainstudio.core.folders import expand_folders

    return expand_folders(data, "manifest.json", "session", option="--data ")


def _config(out: Path, epochs, batch, lr, threads, max_steps, time_limit, seed, device, resume, progress,
            select: str = "val_loss", lr_decay: str = "none"):
    from terrainstudio.learn.trainer import TrainConfig

    return TrainConfig(out_dir=out, epochs=epochs, batch_size=batch, lr=lr, lr_decay=lr_decay, threads=threads, max_steps=max_steps,
                       time_limit_s=time_limit, seed=seed, device=device, resume=resume, progress=progress,
                       keep_last=False, select_metric=select)


@train_app.command("support")
def support_cmd(
    method: str = typer.Option("r", "--method", help="r | r+kkt | r+p (doc 000 Table I)"),
    soft: bool = typer.Option(False, "--soft", help="soft-terrain network (sec. III-A2): support = h_r - relu(diff)"),
    data: List[Path] = typer.Option(..., "--data", help="session folder or folder of sessions (repeatable)"),
    out: Path = typer.Option(..., "--out", help="checkpoint folder to write, e.g. models/rigid_r_kkt"),
    val: Optional[List[Path]] = typer.Option(None, "--val", help="validation sessions (default: split --data)"),
    features: Optional[bool] = typer.Option(None, "--features/--no-features", help="visual feature channels (default: on with --soft)"),
    init: Optional[Path] = typer.Option(None, "--init", help="start from this checkpoint (r -> r+kkt; rigid -> the soft model's h_r)"),
    regressor: Optional[Path] = typer.Option(None, "--regressor", help="r+p: the frozen pose regressor checkpoint"),
    epochs: int = typer.Option(10, "--epochs"),
    crop: int = typer.Option(128, "--crop", help="training crop size in cells (multiple of 4); 0: whole maps"),
    val_crop: int = typer.Option(128, "--val-crop", help="validation crop (centred on the keyframe); 0: whole maps"),
    batch: int = typer.Option(8, "--batch"),
    lr: float = typer.Option(1e-4, "--lr", help="Adam learning rate (doc 000: 1e-4)"),
    lr_decay: str = typer.Option("none", "--lr-decay", help="none (constant) | cosine (from --lr to 0 over --max-steps, which it needs)"),
    width: int = typer.Option(12, "--width", help="channels of the networks' first stage"),
    soft_width: int = typer.Option(8, "--soft-width", help="channels of the soft adjustment's first stage"),
    envelopes: Optional[str] = typer.Option(None, "--envelopes", help="soft: lower-envelope windows in cells, e.g. 5,9,15 (default 5)"),
    max_poses: int = typer.Option(32, "--max-poses", help="ground-truth poses per sample"),
    w_kkt: float = typer.Option(1.0, "--w-kkt", help="weight of the KKT-loss"),
    kkt_c: float = typer.Option(100.0, "--kkt-c", help="C of the KKT-loss: weight of its primal-feasibility term (doc 000: 100)"),
    w_l2: float = typer.Option(0.01, "--w-l2", help="soft: weight of mean((support - h_r)^2)"),
    w_p: float = typer.Option(1.0, "--w-p", help="r+p: weight of the pose-predicting loss"),
    asym: float = typer.Option(1.0, "--asym", help="asymmetry a of the reconstruction loss (1: L2)"),
    pose_source: str = typer.Option("auto", "--pose-source", help="auto | truth | recorded"),
    max_pose_rate: Optional[float] = typer.Option(None, "--max-pose-rate", help="deg/s: leave out training poses whose roll or pitch rate exceeds this (quasi-static poses only; default: all)"),
    threads: Optional[int] = typer.Option(None, "--threads", help="torch threads on the CPU"),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", help="stop after this many optimiser steps"),
    time_limit: Optional[float] = typer.Option(None, "--time-limit", help="stop after this many seconds"),
    seed: int = typer.Option(0, "--seed"),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda[:i]"),
    resume: bool = typer.Option(False, "--resume", help="continue from OUT/last/"),
    select: str = typer.Option("val_loss", "--select", help="validation metric that picks the checkpoint (min): val_loss, val_pose, val_kkt, ..."),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
) -> None:
    """Train a doc 000 support-terrain network and write its checkpoint (safetensors + model card)."""
    from terrainstudio.learn.support.losses import LossWeights
    from terrainstudio.learn.support.train import SupportOptions, SupportTask

    try:
        sessions = _sessions(data)
        opts = SupportOptions(
            method=method, soft=soft, features=features, crop=crop or None, val_crop=val_crop or None,
            max_poses=max_poses, width=width, soft_width=soft_width, pose_source=pose_source,
            envelopes=[int(k) for k in envelopes.split(",")] if envelopes else None,
            weights=LossWeights(a=asym, kkt=w_kkt, l2=w_l2, p=w_p, C=kkt_c), init=str(init) if init else None,
            regressor=str(regressor) if regressor else None,
            val_sessions=[str(p) for p in _sessions(val)] if val else None, kkt_threads=threads,
            max_pose_rate=max_pose_rate,
        )
        cfg = _config(out, epochs, batch, lr, threads, max_steps, time_limit, seed, device, resume, False, select, lr_decay)
        task = SupportTask(sessions, opts, seed=cfg.seed)  # bad input fails here, before a job starts
    except (ValueError, FileNotFoundError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    from terrainstudio.workspace import Workspace

    Path(out).parent.mkdir(parents=True, exist_ok=True)
    ws = Workspace(Path(out).parent)  # the job needs no session of this folder: the data come from --data
    job = ws.jobs.follow(ws.submit_training(sessions, opts, cfg, task=task), bar=progress)
    ws.close()
    if job.status == "failed":
        typer.echo(f"error: {job.error}", err=True)
        raise typer.Exit(2)
    r = job.result
    shown = ", ".join(f"{k} {v:.4g}" for k, v in r["metrics"].items() if isinstance(v, (int, float)))
    typer.echo(f"{'cancelled: kept' if job.status == 'cancelled' else 'wrote'} {r['out']} ({r['method']}, "
               f"{r['n_parameters']} parameters, {r['train_time_s']:.0f} s): {shown}")
    if job.status == "cancelled":
        raise typer.Exit(130)


@train_app.command("pose-regressor")
def pose_regressor_cmd(
    data: List[Path] = typer.Option(..., "--data", help="session folder or folder of sessions (repeatable)"),
    out: Path = typer.Option(..., "--out", help="checkpoint folder to write"),
    maps: Optional[Path] = typer.Option(None, "--maps", help="support checkpoint whose predictions are the terrains (doc 000: a pretrained h_theta); default: filled ground truth"),
    epochs: int = typer.Option(20, "--epochs"),
    batch: int = typer.Option(64, "--batch"),
    lr: float = typer.Option(1e-3, "--lr"),
    random_per_map: int = typer.Option(16, "--random-per-map", help="synthetic poses solved per map (eq. 5)"),
    passes: int = typer.Option(2, "--passes", help="random crops per training keyframe"),
    threads: Optional[int] = typer.Option(None, "--threads"),
    max_steps: Optional[int] = typer.Option(None, "--max-steps"),
    time_limit: Optional[float] = typer.Option(None, "--time-limit"),
    seed: int = typer.Option(0, "--seed"),
    device: str = typer.Option("auto", "--device"),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
) -> None:
    """Train the pose regressor g_omega (doc 000 eq. 6) on real poses and poses solved on the maps (eq. 5)."""
    from terrainstudio.learn.support.pose_regressor import RegressorOptions, train_regressor

    try:
        sessions = _sessions(data)
        opts = RegressorOptions(maps=str(maps) if maps else None, random_per_map=random_per_map, passes=passes)
        cfg = _config(out, epochs, batch, lr, threads, max_steps, time_limit, seed, device, False, progress)
        res = train_regressor(sessions, opts, cfg)
    except (ValueError, FileNotFoundError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    typer.echo(f"wrote {res.best_dir} (pose regressor, {res.card.n_parameters} parameters, {res.card.train_time_s:.0f} s)")


def register(app: typer.Typer) -> None:
    app.add_typer(train_app, name="train")
