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

from terrainstudio.commands._common import DATA_DIR_HELP, AsJson, DataFolders, ModelFolders, open_workspace, run_evaluation
from terrainstudio.commands.train import _sessions, train_app
from terrainstudio.learn.cli_eval import evaluate_app

__all__ = ["register"]


@train_app.command("holds")
def train_holds_cmd(
    data: List[Path] = typer.Option(..., "--data", help="session folder or folder of sessions (repeatable)"),
    out: Path = typer.Option(..., "--out", help="checkpoint folder to write, e.g. models/holds_cnn"),
    method: str = typer.Option("cnn", "--method", help="cnn | no_angle | i_only | d_only | svm (doc 004 Table II), or a comma list: then --out is a folder and each model goes to OUT/holds_<method>"),
    seeds: Optional[str] = typer.Option(None, "--seeds", help="comma list of training seeds (several: OUT/holds_<method>_s<seed> beside the first seed's); default --seed"),
    val: Optional[List[Path]] = typer.Option(None, "--val", help="validation sessions (default: every 5th image)"),
    source: str = typer.Option("truth", "--source", help="truth (simulated masks) | painted (the label store)"),
    epochs: int = typer.Option(1000, "--epochs"),
    epoch_size: int = typer.Option(8192, "--epoch-size", help="augmented patches per epoch (0: all 9 x N)"),
    val_every: int = typer.Option(5, "--val-every", help="without --val: every N-th image of each session validates"),
    batch: int = typer.Option(32, "--batch"),
    lr: float = typer.Option(1e-3, "--lr", help="Adam learning rate"),
    lr_decay: str = typer.Option("none", "--lr-decay", help="none (constant) | cosine (from --lr to 0 over --max-steps, which it needs)"),
    class_weight: bool = typer.Option(True, "--class-weight/--no-class-weight", help="weight positive labels by negatives / positives"),
    kernel: int = typer.Option(3, "--kernel", help="convolution kernel size"),
    standardize: bool = typer.Option(False, "--standardize/--no-standardize", help="scale each input channel to unit std over the training patches (a constant of the checkpoint; on in the shipped models' recipe, scripts/train_models.sh)"),
    dropout: float = typer.Option(0.0, "--dropout", help="dropout probability on the CNN's two hidden fully connected layers while training (0: none; the shipped models: 0.5)"),
    svm_c: float = typer.Option(0.1, "--svm-c", help="svm: the LinearSVC's C"),
    threads: Optional[int] = typer.Option(None, "--threads", help="torch threads on the CPU"),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", help="stop after this many optimiser steps"),
    time_limit: Optional[float] = typer.Option(None, "--time-limit", help="stop after this many seconds"),
    seed: int = typer.Option(0, "--seed"),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda[:i]"),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
) -> None:
    """Train a doc 004 hold model and write its checkpoint (safetensors + model card)."""
    from terrainstudio.learn.holds.train import HoldsOptions, train_holds, train_table_ii
    from terrainstudio.learn.trainer import TrainConfig

    try:
        sessions = _sessions(data)
        opts = HoldsOptions(method="cnn", source=source, class_weight=class_weight, kernel=kernel, svm_c=svm_c, standardize=standardize,
                            dropout=dropout,
                            val_sessions=[str(p) for p in _sessions(val)] if val else None,
                            epoch_size=epoch_size or None, val_every=val_every)
        cfg = TrainConfig(out_dir=out, epochs=epochs, batch_size=batch, lr=lr, lr_decay=lr_decay, threads=threads, max_steps=max_steps,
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
        methods = [m.strip() for m in method.split(",") if m.strip()]
        seed_list = [int(v) for v in seeds.split(",")] if seeds else [seed]
        for m in methods:
            HoldsOptions(method=m)  # a bad method name fails before any data are cut
        if len(methods) == 1 and len(seed_list) == 1:
            import dataclasses

            cfg = dataclasses.replace(cfg, seed=seed_list[0])
            results = [train_holds(sessions, dataclasses.replace(opts, method=methods[0]), cfg, **kw)]
        else:
            results = train_table_ii(sessions, methods, opts, cfg, out, seeds=seed_list, **kw)
    except (ValueError, FileNotFoundError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    for d, card in results:
        m = card.metrics
        shown = ", ".join(f"{k} {m[k]:.3f}" for k in ("val_foot_f1", "val_hand_f1", "val_foot_balanced_error",
                                                      "val_hand_balanced_error") if isinstance(m.get(k), (int, float)))
        typer.echo(f"wrote {d} ({card.method}, {card.n_parameters} parameters, {card.train_time_s:.0f} s): {shown}")


@evaluate_app.command("holds")
def evaluate_holds_cmd(
    models: ModelFolders,
    data: DataFolders,
    as_json: AsJson = False,
    threshold: float = typer.Option(0.5, "--threshold", help="probability at which a patch counts as a hold"),
    source: str = typer.Option("truth", "--source", help="truth | painted"),
    write_card: bool = typer.Option(False, "--write-card", help="store each model's Table I / II scores in its model card (metrics.eval)"),
) -> None:
    """Doc 004 Table I (per terrain / session) and Table II (per model): classification error (c),
    regression error in patch px (r), precision, recall, F1 and balanced error for foot and hand."""
    from terrainstudio.learn.holds.evaluate import evaluate_holds, format_text, json_safe

    def evaluate(sessions):
        if not 0.0 < threshold < 1.0:
            raise ValueError(f"--threshold: expected a probability in (0, 1), found {threshold}")
        kw = {}
        if source == "painted":
            from terrainstudio.workspace import Workspace

            kw["hold_store"] = Workspace(Path(sessions[0]).resolve().parent).hold_store
        return evaluate_holds(models, sessions, threshold=threshold, source=source, **kw)

    def record(res, sessions):
        if not write_card:
            return
        from terrainstudio.learn.checkpoint import read_card
        from terrainstudio.learn.checkpoint import write_card as _write

        for m in res["models"]:
            card = read_card(m["path"])
            card.metrics["eval"] = json_safe({"sessions": [Path(p).name for p in sessions], "threshold": threshold,
                                              "table_ii": res["table_ii"][m["name"]], "table_i": res["table_i"][m["name"]],
                                              "data": res["data"]})
            _write(m["path"], card)

    run_evaluation(evaluate, data, as_json, format_text, record=record, to_json=json_safe, code=1)


def register(app: typer.Typer) -> None:
    """``plan-holds``; ``train holds`` / ``evaluate holds`` join the groups of their own modules."""

    @app.command("plan-holds")
    def plan_holds_cmd(
        session: Path = typer.Argument(..., help="the session folder"),
        image: int = typer.Option(..., "--image", help="image index m of the camera"),
        camera: Optional[str] = typer.Option(None, "--camera", help="camera (default: the first with depth)"),
        model: Optional[str] = typer.Option(None, "--model", help="hold model name (models/ or <data folder>/models/; default holds_cnn)"),
        threshold: float = typer.Option(0.5, "--threshold", help="probability at which a prediction is a hold"),
        as_json: bool = typer.Option(False, "--json", help="print the whole plan as JSON"),
        data_dir: Optional[Path] = typer.Option(None, "--data-dir", help=DATA_DIR_HELP),
    ) -> None:
        """Doc 004 sec. IV: the coarse route on one image from its predicted holds (k-means k = 30,
        reach 0.7 m, spacing 0.3 m, Flex score, Dijkstra on the 60 x 80 grid)."""
        import json

        from terrainstudio.workspace.errors import InvalidRequest, NotFound
        from terrainstudio.workspace.holds_model import plan_route_image

        ws, sid = open_workspace(session, data_dir, None)
        try:
            reader = ws.reader(sid)
            cam = camera or next((c for c in (reader.cameras or []) if reader.camera(c).has_depth), None)
            if cam is None:
                raise InvalidRequest(f"session {reader.name!r}: expected a camera with depth images, found none")
            res = plan_route_image(ws, sid, cam, image, model, threshold)
        except (InvalidRequest, NotFound, ValueError) as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(1)
        if as_json:
            typer.echo(json.dumps(res))
            return
        if not res["found"]:
            typer.echo(f"no route ({res['model']}, {res['n_holds']} holds): {res.get('reason')}")
            return
        limbs = ("left front", "right front", "left rear", "right rear")
        typer.echo(f"route on {cam}/{image} ({res['model']} v{res['version']}, {res['n_holds']} holds, "
                   f"{1000 * res['time_s']:.0f} ms): {len(res['path'])} body positions from pixel "
                   f"{[round(v) for v in res['start']]} to {[round(v) for v in res['goal']]}, cost {res['cost']:.2f}, "
                   f"Flex min {min(res['flex']):.2f}")
        for s in res["steps"]:
            h = res["holds"][s["hold"]]
            typer.echo(f"  step at position {s['vertex']:3d}: {limbs[s['limb']]:<11} -> {h['kind']} hold at pixel "
                       f"{[round(v) for v in h['px']]}, {h['xyz']} m")
