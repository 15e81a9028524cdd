"""Training as a job: the one place that runs the learn trainer under a :class:`JobContext`
(progress per step, cancel after the current step keeping the selected checkpoint)."""

from __future__ import annotations

from .jobs import JobContext

__all__ = ["train_in_job"]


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
