"""``terrainstudio train holds`` / ``evaluate holds`` / ``plan-holds`` (doc 004 hold models).

``train holds --method cnn|no_angle|i_only|d_only|svm --data DIR... --out DIR`` trains one model of
doc 004 Table II (``svm``: the sec. III-E baseline, fitted by scikit-learn) on the simulator's true
hold masks (``--source truth``) or the painted ones (``--source painted``: the label store of each
session's data folder). ``evaluate holds MODEL... --data DIR...`` prints Table I (per terrain and
session) and Table II (per model), ``--json`` the whole result. Bad input prints one ``error:`` line
and exits with status 2 (train) or 1 (evaluate).
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from terrainstudio.commands.train import _sessions, train_app
from terrainstudio.learn.cli_eval import evaluate_app

__all__ = ["register"]


@train_app.command("holds")
def train_holds_cmd(
    data: List[Path] = typer.Option(..., "--data", help="session folder or folder of sessions (repeatable)"),
    out: Path = typer.Option(..., "--out", help="checkpoint folder to write, e.g. models/holds_cnn"),
    method: str = typer.Option("cnn", "--method", help="cnn | no_angle | i_only | d_only | svm (doc 004 Table II)"),
    val: Optional[List[Path]] = typer.Option(None, "--val", help="validation sessions (default: every 5th image)"),
    source: str = typer.Option("truth", "--source", help="truth (simulated masks) | painted (the label store)"),
    epochs: int = typer.Option(1000, "--epochs"),
    epoch_size: int = typer.Option(8192, "--epoch-size", help="augmented patches per epoch (0: all 9 x N)"),
    batch: int = typer.Option(32, "--batch"),
    lr: float = typer.Option(1e-3, "--lr", help="Adam learning rate"),
    class_weight: bool = typer.Option(True, "--class-weight/--no-class-weight", help="weight positive labels by negatives / positives"),
    kernel: int = typer.Option(3, "--kernel", help="convolution kernel size"),
    svm_c: float = typer.Option(0.1, "--svm-c", help="svm: the LinearSVC's C"),
    threads: Optional[int] = typer.Option(None, "--threads", help="torch threads on the CPU"),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", help="stop after this many optimiser steps"),
    time_limit: Optional[float] = typer.Option(None, "--time-limit", help="stop after this many seconds"),
    seed: int = typer.Option(0, "--seed"),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda[:i]"),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
) -> None:
    """Train a doc 004 hold model and write its checkpoint (safetensors + model card)."""
    from terrainstudio.learn.holds.train import HoldsOptions, train_holds
    from terrainstudio.learn.trainer import TrainConfig

    try:
        sessions = _sessions(data)
        opts = HoldsOptions(method=method, source=source, class_weight=class_weight, kernel=kernel, svm_c=svm_c,
                            val_sessions=[str(p) for p in _sessions(val)] if val else None,
                            epoch_size=epoch_size or None)
        cfg = TrainConfig(out_dir=out, epochs=epochs, batch_size=batch, lr=lr, threads=threads, max_steps=max_steps,
                          time_limit_s=time_limit, seed=seed, device=device, progress=progress, keep_last=False,
                          select_metric="val_f1", select_mode="max")
        kw = {}
        if source == "painted":
            from terrainstudio.workspace import Workspace

            parents = {Path(p).resolve().parent for p in sessions}
            if len(parents) != 1:
                raise ValueError("--source painted: expected sessions of one data folder (one label store)")
            kw["hold_store"] = Workspace(parents.pop()).hold_store
        import torch

        if threads:
            torch.set_num_threads(threads)
        d, card = train_holds(sessions, opts, cfg, **kw)
    except (ValueError, FileNotFoundError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    m = card.metrics
    shown = ", ".join(f"{k} {m[k]:.3f}" for k in ("val_foot_f1", "val_hand_f1", "val_foot_balanced_error",
                                                  "val_hand_balanced_error") if isinstance(m.get(k), (int, float)))
    typer.echo(f"wrote {d} ({card.method}, {card.n_parameters} parameters, {card.train_time_s:.0f} s): {shown}")


@evaluate_app.command("holds")
def evaluate_holds_cmd(
    models: List[Path] = typer.Argument(..., help="hold checkpoint folders, or folders of them (e.g. models/)"),
    data: List[Path] = typer.Option(..., "--data", help="session folder or folder of sessions (repeatable)"),
    as_json: bool = typer.Option(False, "--json", help="print the result as JSON"),
    threshold: float = typer.Option(0.5, "--threshold", help="probability at which a patch counts as a hold"),
    source: str = typer.Option("truth", "--source", help="truth | painted"),
) -> None:
    """Doc 004 Table I (per terrain / session) and Table II (per model): classification error (c),
    regression error in patch px (r), precision, recall, F1 and balanced error for foot and hand."""
    import json

    from terrainstudio.learn.holds.evaluate import evaluate_holds, format_text

    try:
        if not 0.0 < threshold < 1.0:
            raise ValueError(f"--threshold: expected a probability in (0, 1), found {threshold}")
        sessions = _sessions(data)
        kw = {}
        if source == "painted":
            from terrainstudio.workspace import Workspace

            kw["hold_store"] = Workspace(Path(sessions[0]).resolve().parent).hold_store
        res = evaluate_holds(models, sessions, threshold=threshold, source=source, **kw)
    except (ValueError, FileNotFoundError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1)
    typer.echo(json.dumps(res, indent=1) if as_json else format_text(res), nl=as_json)


def register(app: typer.Typer) -> None:
    """The commands join the ``train`` / ``evaluate`` groups (registered by their own modules)."""
