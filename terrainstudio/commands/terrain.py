"""``terrainstudio train terrain`` and ``terrainstudio evaluate terrain`` (doc 001, docs/TERRAIN.md).

``train terrain --data DIR... --out models/NAME`` trains the ERFNet-like segmentation + ground
reaction score network on the sessions' propagated foothold labels (``derived/labels``; with
``--labels truth`` the simulator's true change times are first turned into transitions and
propagated: the weak-label path a user takes, for simulated training runs). It runs as a job of
kind ``train_terrain`` (tqdm bar; Ctrl-C cancels after the current step, keeping the checkpoint).

``evaluate terrain MODEL... --data DIR... [--json]``: mean per-class accuracy against the
simulator's true class images, the confusion matrix and the score's error.

Bad input prints one ``error:`` line and exits with code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from terrainstudio.commands._common import AsJson, DataFolders, ModelFolders, run_evaluation
from terrainstudio.commands._common import fail as _fail
from terrainstudio.commands.train import _sessions, train_app
from terrainstudio.learn.cli_eval import evaluate_app

__all__ = ["register"]


@train_app.command("terrain")
def train_terrain_cmd(
    data: List[Path] = typer.Option(..., "--data", help="session folder or folder of sessions (repeatable)"),
    out: Path = typer.Option(..., "--out", help="checkpoint folder to write, e.g. models/terrain_erfnet"),
    val: Optional[List[Path]] = typer.Option(None, "--val", help="validation sessions (selection on their weak labels)"),
    labels: str = typer.Option("propagated", "--labels", help="propagated (derived/labels as they are) | truth (simulated runs: propagate the true change times first)"),
    steps: Optional[int] = typer.Option(None, "--steps", help="stop after this many optimiser steps"),
    epochs: int = typer.Option(20, "--epochs"),
    batch: int = typer.Option(8, "--batch"),
    lr: float = typer.Option(2e-3, "--lr"),
    mean_teacher: bool = typer.Option(True, "--mean-teacher/--no-mean-teacher", help="Mean Teacher consistency on all pixels"),
    every: int = typer.Option(1, "--every", help="use every n-th image"),
    lighting_aug: bool = typer.Option(False, "--lighting-aug", help="also randomise the illumination (gain, tint, a shadow)"),
    threads: Optional[int] = typer.Option(1, "--threads", help="torch threads on the CPU"),
    time_limit: Optional[float] = typer.Option(None, "--time-limit", help="stop after this many seconds"),
    seed: int = typer.Option(0, "--seed"),
    device: str = typer.Option("cpu", "--device"),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
) -> None:
    """Doc 001: train the terrain class + ground reaction score network from weak labels."""
    from terrainstudio.learn.terrain.dataset import prepare_weak_labels
    from terrainstudio.learn.terrain.train import TerrainOptions, TerrainTask
    from terrainstudio.learn.trainer import TrainConfig

    if labels not in ("propagated", "truth"):
        _fail(ValueError(f"--labels: expected 'propagated' or 'truth', found {labels!r}"))
    try:
        sessions = _sessions(data)
        vals = _sessions(val) if val else []
        if labels == "truth":
            for s in sessions + vals:
                rep = prepare_weak_labels(s)
                for w in rep["warnings"]:
                    typer.echo(f"warning: {s.name}: {w}", err=True)
        opts = TerrainOptions(mean_teacher=mean_teacher, every=every, lighting_aug=lighting_aug,
                              val_sessions=[str(v) for v in vals] or None)
        cfg = TrainConfig(out_dir=out, epochs=epochs, batch_size=batch, lr=lr, threads=threads, max_steps=steps,
                          time_limit_s=time_limit, seed=seed, device=device, progress=False, keep_last=False,
                          select_metric="val_mean_acc" if vals else "train_loss", select_mode="max" if vals else "min")
        task = TerrainTask([str(s) for s in sessions + vals], opts, seed=seed)
    except (ValueError, FileNotFoundError) as e:
        _fail(e)
    from terrainstudio.workspace import Workspace
    from terrainstudio.workspace.terrain import submit_terrain_training

    Path(out).parent.mkdir(parents=True, exist_ok=True)
    ws = Workspace(Path(out).parent)
    job = ws.jobs.follow(submit_terrain_training(ws, [str(s) for s in sessions + vals], opts, cfg, task=task), bar=progress)
    ws.close()
    if job.status == "failed":
        _fail(RuntimeError(job.error))
    r = job.result
    shown = ", ".join(f"{k} {v:.4g}" for k, v in r["metrics"].items() if isinstance(v, (int, float)) and k.startswith("val_m"))
    typer.echo(f"{'cancelled: kept' if job.status == 'cancelled' else 'wrote'} {r['out']} ({r['method']}, "
               f"{r['n_parameters']} parameters, {r['train_time_s']:.0f} s) {shown}")
    if job.status == "cancelled":
        raise typer.Exit(130)


def format_text(results: list[dict]) -> str:
    lines = []
    for r in results:
        lines.append(f"{r['name']} ({r['method']}): mean per-class accuracy {100 * r['mean_class_accuracy']:.1f} % "
                     f"over {r['pixels']} pixels of {r['images']} images")
        cls = r["classes"]
        lines.append("  " + "  ".join(f"{c} {100 * a:.1f} %" if a is not None else f"{c} -"
                                      for c, a in r["per_class_accuracy"].items()))
        w = max(len(c) for c in cls) + 2
        lines.append("  confusion (rows: true, columns: predicted)")
        lines.append("  " + " " * w + "".join(f"{c:>10}" for c in cls))
        for c, row in zip(cls, r["confusion"]):
            lines.append("  " + f"{c:<{w}}" + "".join(f"{v:>10}" for v in row))
        s = r["score"]
        if s["pixels"]:
            lines.append(f"  ground reaction score: RMSE {s['rmse']:.3f}, MAE {s['mae']:.3f}, NLL (eq. 2) {s['nll']:.3f} "
                         f"on {s['pixels']} foothold pixels")
        else:
            lines.append("  ground reaction score: no scored foothold pixel (no foot forces)")
    return "\n".join(lines) + "\n"


@evaluate_app.command("terrain")
def evaluate_terrain_cmd(
    models: ModelFolders,
    data: DataFolders,
    as_json: AsJson = False,
    threads: Optional[int] = typer.Option(1, "--threads"),
) -> None:
    """Doc 001 Table I on simulated runs: per-class and mean per-class accuracy against the true
    class images, confusion matrix, and the ground reaction score's error."""
    import torch

    from terrainstudio.learn.terrain.evaluate import evaluate_terrain

    if threads:
        torch.set_num_threads(threads)
    run_evaluation(lambda sessions: evaluate_terrain(models, sessions), data, as_json, format_text)


def register(app: typer.Typer) -> None:
    """The commands are added to the existing ``train`` / ``evaluate`` groups on import."""
    return None
