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
        allow_host: list[str] = typer.Option([], "--allow-host", help="another host name the browser may use for this server "
                                             "(repeatable; '*' = any; default: the bound host, localhost, 127.0.0.1, [::1])"),
        max_body_mb: float = typer.Option(16.0, help="largest request body accepted, MiB"),
        models: list[Path] = typer.Option([], "--models", help="a folder of checkpoints (or one checkpoint) to offer besides models/ (repeatable)"),
    ) -> None:
        """Serve the session browser, replay, 3D view and API at http://HOST:PORT."""
        import secrets

        import uvicorn

        from .app import create_app
        from .auth import is_loopback
        from .security import SecurityConfig

        if not data_dir.is_dir():
            raise typer.BadParameter(f"expected an existing folder, found {str(data_dir)!r}", param_hint="DATA_DIR")
        if not is_loopback(host) and not token:
            token = secrets.token_urlsafe(24)
        security = SecurityConfig.for_bind(host, allow_hosts=allow_host, max_body_bytes=int(max_body_mb * 1024 * 1024))
        from terrainstudio.workspace import Workspace

        ws = Workspace(data_dir, db=db)
        for m in models:
            if not m.exists():
                raise typer.BadParameter(f"expected a folder of checkpoints, found {str(m)!r}", param_hint="--models")
        offered = ws.add_models(models) if models else []
        app = create_app(ws, token=token, viser_port=viser_port, start_viser=True, security=security)
        st = app.state.ts
        try:
            valid, invalid = st.sessions.scan()
        except Exception as exc:  # listing must never stop the server from starting
            valid, invalid = [], []
            typer.echo(f"warning: could not list sessions of {data_dir}: {exc}", err=True)
        typer.echo(f"TerrainStudio serving {st.workspace.data_dir}")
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
        learned = [m["name"] for m in ws.methods() if m.get("info", {}).get("learned")]
        typer.echo(f"  learned models: {', '.join(learned) if learned else 'none'}" + (f" ({len(offered)} from --models)" if offered else ""))
        for folder, why in ws.model_errors().items():
            typer.echo(f"  warning: model {folder} not offered: {why}", err=True)
        typer.echo(f"  answers to hosts: {', '.join(sorted(security.allowed_hosts))} (add one with --allow-host)")
        typer.echo(f"  open {url}")
        uvicorn.run(app, host=host, port=port, log_level="warning", ws="websockets-sansio")
