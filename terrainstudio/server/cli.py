"""``terrainstudio serve``: the web app on a data folder."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("serve")
    def serve(
        data_dir: Path = typer.Argument(Path("sample_data"), help="folder of recorded sessions"),
        host: str = typer.Option("127.0.0.1", help="interface to bind (anything but loopback requires a token)"),
        port: int = typer.Option(8000, help="HTTP port"),
        token: Optional[str] = typer.Option(None, help="access token (generated when bound to non-loopback)"),
        db: Optional[Path] = typer.Option(None, help="label database (default DATA_DIR/labels.sqlite)"),
        viser_port: int = typer.Option(0, help="port of the in-process viser server on 127.0.0.1 (0 = any free)"),
    ) -> None:
        """Serve the session browser, replay, 3D view and API at http://HOST:PORT."""
        import secrets

        import uvicorn

        from .app import create_app
        from .auth import is_loopback

        if not data_dir.is_dir():
            raise typer.BadParameter(f"expected an existing folder, found {str(data_dir)!r}", param_hint="DATA_DIR")
        if not is_loopback(host) and not token:
            token = secrets.token_urlsafe(24)
        app = create_app(data_dir, token=token, db_path=db, viser_port=viser_port, start_viser=True)
        st = app.state.ts
        try:
            valid, invalid = st.sessions.scan()
        except Exception as exc:  # listing must never stop the server from starting
            valid, invalid = [], []
            typer.echo(f"warning: could not list sessions of {data_dir}: {exc}", err=True)
        typer.echo(f"TerrainStudio serving {st.data_dir}")
        typer.echo(f"  {len(valid)} valid session(s):")
        for sid, _ in valid:
            typer.echo(f"    {sid}")
        if invalid:
            typer.echo(f"  {len(invalid)} invalid session(s):")
            for sid, _, probs in invalid:
                typer.echo(f"    {sid}:")
                for p in probs[:10]:
                    typer.echo(f"      - {p.get('file', '')} {p.get('field', '')}: {p.get('message', p)}")
        shown_host = "127.0.0.1" if host in ("0.0.0.0", "::") else host
        url = f"http://{shown_host}:{port}/"
        if token:
            url += f"?token={token}"
        if st.viz is not None:
            typer.echo(f"  viser 3D server on 127.0.0.1:{st.viz.port} (proxied under /viser/)")
        typer.echo(f"  open {url}")
        uvicorn.run(app, host=host, port=port, log_level="warning", ws="websockets-sansio")
