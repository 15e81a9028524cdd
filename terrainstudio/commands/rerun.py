"""``terrainstudio log-rerun``: write a rerun recording (``.rrd``) of a session.

Example::

    terrainstudio log-rerun data/run1 --out run1.rrd --frames 0:2000 --with-derived
    terrainstudio log-rerun data/run1 --out li.rrd --with-derived --map-method li --pose-method li,rigid_r_kkt
    rerun run1.rrd            # open it in the rerun viewer
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Optional

import typer

from ._common import DATA_DIR_HELP, fail, open_workspace

__all__ = ["register", "log_rerun"]


def log_rerun(
    session: Path = typer.Argument(..., help="Session folder."),
    out: Path = typer.Option(..., "--out", "-o", help="The .rrd file to write."),
    frames: Optional[str] = typer.Option(None, "--frames", help="Half-open frame range A:B (like a Python slice; A: and :B allowed)."),
    with_derived: bool = typer.Option(
        False, "--with-derived", help="Include every cached map method's maps and every pose source's poses from <session>/derived, with their errors vs ground truth."
    ),
    db: Optional[Path] = typer.Option(None, "--db", help="Label store (default <data-dir>/labels.sqlite, the store `serve` uses)."),
    no_labels: bool = typer.Option(False, "--no-labels", help="Leave labels out."),
    data_dir: Optional[Path] = typer.Option(None, "--data-dir", help=DATA_DIR_HELP),
    cameras: Optional[str] = typer.Option(None, "--cameras", help="Comma-separated camera names (default: all)."),
    image_every: int = typer.Option(1, "--image-every", min=1, help="Log every n-th camera image."),
    depth: str = typer.Option("encoded", "--depth", help="Depth images: encoded (16-bit PNG), raw (DepthImage) or none."),
    max_meshes: int = typer.Option(200, "--max-meshes", min=0, help="At most this many keyframes get 3-D terrain meshes."),
    mesh_stride: int = typer.Option(4, "--mesh-stride", min=1, help="Mesh decimation (4: 256x256 -> 64x64 vertices)."),
    lidar_every: int = typer.Option(0, "--lidar-every", min=0, help="Log every n-th lidar scan as points (0: none)."),
    pose_method: Optional[str] = typer.Option(
        None, "--pose-method",
        help="With --with-derived: comma-separated pose methods or pose sources (the map a pose was solved on: li, a model name, ...) to log (default: all, each its newest result).",
    ),
    map_method: Optional[str] = typer.Option(
        None, "--map-method", help="With --with-derived: comma-separated cached map methods to log (default: all, each its newest result)."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Write a rerun recording of SESSION: trajectory, robot, heightmaps, images, labels, predictions."""
    from terrainstudio.viz.rerun_log import RerunLogConfig, parse_frames

    if db is not None and not Path(db).is_file():
        fail(ValueError(f"--db: expected an existing label store file, found {str(db)!r}"))
    ws, sid = open_workspace(session, data_dir, db)
    reader = ws.reader(sid)
    try:
        cfg = RerunLogConfig(
            frames=parse_frames(frames, int(reader.n_frames)),
            with_derived=with_derived,
            cameras=[c.strip() for c in cameras.split(",") if c.strip()] if cameras else None,
            image_every=image_every,
            depth=depth,
            max_meshes=max_meshes,
            mesh_stride=mesh_stride,
            lidar_every=lidar_every,
            pose_method=pose_method,
            map_method=map_method,
        )
    except ValueError as exc:
        fail(exc)
    job = ws.submit_recording(sid, cfg, labels=not no_labels, out=out)
    ws.jobs.follow(job, bar=not quiet, desc="log-rerun")
    ws.close()
    if job.status != "done":
        fail(RuntimeError(f"log-rerun {job.status}: {job.error or job.message}"))
    summary = SimpleNamespace(**job.result["summary"])
    typer.echo(
        f"wrote {summary.path} ({summary.bytes / 1e6:.1f} MB) in {summary.seconds:.1f} s: frames {summary.frame_range[0]}:{summary.frame_range[1]}, "
        f"{summary.n_keyframes} keyframes ({summary.n_map_images} map pictures, {summary.n_meshes} meshes), "
        f"images {summary.images}, {summary.n_transitions} transitions"
        + (f", with predictions (maps: {', '.join(summary.map_methods) or '-'}; poses on: {', '.join(summary.pose_sources) or '-'})"
           if summary.with_predictions else "")
    )
    for note in summary.notes:
        typer.echo(f"note: {note}")


def register(app: typer.Typer) -> None:
    """Add ``log-rerun`` to the ``terrainstudio`` command."""
    app.command("log-rerun")(log_rerun)
