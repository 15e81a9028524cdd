"""``terrainstudio holds-dataset`` / ``export-holds`` / ``import-holds`` (hold painting, doc 004).

The session id in the label store is the session folder relative to the data folder
(``--data-dir``, default the session's parent), as the server uses it; the store is
``<data-dir>/labels.sqlite`` unless ``--db`` (:class:`~terrainstudio.workspace.Workspace`).
"""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import DATA_DIR_HELP, DB_HELP, open_workspace
from ._common import fail as _fail


def _open(session: Path, data_dir: Path | None, db: Path | None):
    """(workspace, reader, session id, HoldStore) of SESSION / --data-dir / --db."""
    ws, sid = open_workspace(session, data_dir, db)
    return ws, ws.reader(sid), sid, ws.hold_store


def register(app: typer.Typer) -> None:
    @app.command("holds-dataset")
    def holds_dataset_cmd(
        session: Path = typer.Argument(..., help="the session folder"),
        out: Path = typer.Option(..., "--out", "-o", help="output .npz"),
        source: str = typer.Option("painted", "--source", help="painted (label store) | truth (simulator's true holds)"),
        camera: str | None = typer.Option(None, "--camera", help="only this camera"),
        d_far: str = typer.Option("8.0", "--d-far", help="farthest detectable depth (m) of s_i = round(s_far d_far / d_i), or 'image' for the largest vertex depth"),
        variants: int = typer.Option(9, "--variants", help="augmentation variants per patch (doc 004: 9)"),
        seed: int = typer.Option(0, "--seed", help="augmentation seed"),
        tilt: float | None = typer.Option(None, "--tilt", help="camera tilt (rad) for cameras that recorded none"),
        compress: bool = typer.Option(False, "--compress", help="np.savez_compressed"),
        data_dir: Path | None = typer.Option(None, "--data-dir", help=DATA_DIR_HELP),
        db: Path | None = typer.Option(None, "--db", help=DB_HELP),
    ) -> None:
        """Doc 004 patch dataset: 14 x 19 perspective-corrected 60 x 60 patches per masked image, x9 augmented."""
        import time

        from terrainstudio.labels.patches import PatchConfig
        from terrainstudio.labels.patches_dataset import DatasetRequest, build_session_dataset

        if source not in ("painted", "truth"):
            raise typer.BadParameter(f"expected painted or truth, found {source!r}", param_hint="--source")
        try:
            far = None if d_far == "image" else float(d_far)
        except ValueError:
            raise typer.BadParameter(f"expected metres or 'image', found {d_far!r}", param_hint="--d-far") from None
        _ws, reader, sid, hs = _open(session, data_dir, db)
        t0 = time.perf_counter()
        try:
            cfg = PatchConfig(d_far=far, n_variants=variants)
            ps = build_session_dataset(reader, DatasetRequest(source=source, camera=camera, config=cfg, seed=seed, default_tilt=tilt),
                                       hold_store=hs, session_id=sid)
        except ValueError as exc:
            _fail(exc)
        out.parent.mkdir(parents=True, exist_ok=True)
        ps.save_npz(out, compress=compress)
        n_img = len(ps.sources)
        base = ps.variant == 0
        typer.echo(
            f"{out}: {len(ps)} observations from {n_img} image(s) ({int(base.sum())} patches x {variants}); "
            f"foot positives {int(ps.labels[base, 0].sum())}, hand positives {int(ps.labels[base, 1].sum())}; "
            f"{time.perf_counter() - t0:.2f} s"
        )

    @app.command("export-holds")
    def export_holds_cmd(
        session: Path = typer.Argument(..., help="the session folder"),
        out: Path = typer.Option(..., "--out", "-o", help="output folder"),
        color: bool = typer.Option(False, "--color", help="also write colour previews (foot blue, hand green, both red)"),
        data_dir: Path | None = typer.Option(None, "--data-dir", help=DATA_DIR_HELP),
        db: Path | None = typer.Option(None, "--db", help=DB_HELP),
    ) -> None:
        """Export painted hold masks: grey PNG class maps <out>/<camera>/<m>.png and COCO JSON (pycocotools RLE)."""
        from terrainstudio.labels.holds_coco import export_session_holds

        _ws, reader, sid, hs = _open(session, data_dir, db)
        try:
            res = export_session_holds(hs, sid, out, reader=reader, color=color)
        except ValueError as exc:
            _fail(exc)
        typer.echo(f"{res['n_images']} mask(s), {res['n_annotations']} COCO annotation(s): {res['coco']}")

    @app.command("import-holds")
    def import_holds_cmd(
        session: Path = typer.Argument(..., help="the session folder"),
        paths: list[Path] = typer.Argument(..., help="PNG masks (<camera>/<m>.png, <camera>_<m>.png) or folders of them"),
        camera: str | None = typer.Option(None, "--camera", help="camera of all files (their names are then just <m>.png)"),
        data_dir: Path | None = typer.Option(None, "--data-dir", help=DATA_DIR_HELP),
        db: Path | None = typer.Option(None, "--db", help=DB_HELP),
    ) -> None:
        """Import PNG hold masks (grey 0..3 or blue / green / red) as undoable edits of the painted masks."""
        from terrainstudio.labels.holds_coco import import_png_masks

        _ws, reader, sid, hs = _open(session, data_dir, db)
        try:
            done = import_png_masks(hs, sid, reader, paths, camera=camera)
        except ValueError as exc:
            _fail(exc)
        for d in done:
            typer.echo(f"{d['file']} -> {d['camera']}/{d['image']} (version {d['version']})")

