"""Training as a job: the one place that runs the learn trainer under a :class:`JobContext`
(progress per step, cancel after the current step keeping the selected checkpoint)."""

from __future__ import annotations

from pathlib import Path

from .jobs import JobContext

__all__ = ["train_in_job", "checkpoint_dirs", "APP_MODELS_DIR"]

#: Models trained from the app go to ``<data folder>/models/<name>``.
APP_MODELS_DIR = "models"


def checkpoint_dirs(ws) -> list[tuple[Path, str]]:
    """``(folder, origin)`` of every checkpoint folder (one with a ``card.json``): the shipped ones in
    the checkout's ``models/`` (origin ``"shipped"``), then those trained in the data folder (``"data"``)."""
    out = []
    for root, origin in ((Path(__file__).resolve().parents[2] / "models", "shipped"), (ws.data_dir / APP_MODELS_DIR, "data")):
        if root.is_dir():
            out.extend((d, origin) for d in sorted(root.iterdir()) if (d / "card.json").is_file())
    return out


def train_in_job(ctx: JobContext, task, config) -> dict:
    """Train ``task`` with ``config`` (a :class:`~terrainstudio.learn.trainer.TrainConfig`) inside a job.

    Returns ``{out, stopped, metrics, n_parameters, train_time_s, method}``; a cancel raises
    :class:`~terrainstudio.infer.registry.Cancelled` after setting that result on the job.
    """
    from terrainstudio.infer.registry import Cancelled
    from terrainstudio.learn.trainer import train

    res = train(task, config, on_progress=ctx.progress, should_stop=ctx.cancel_event.is_set)
    result = {"out": str(res.best_dir), "stopped": res.stopped, "metrics": res.card.metrics,
              "n_parameters": res.card.n_parameters, "train_time_s": res.card.train_time_s, "method": res.card.method}
    if res.stopped == "cancelled":
        ctx.job.result = result
        raise Cancelled()
    return result
