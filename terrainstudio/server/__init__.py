"""FastAPI app, routes, websocket, auth: ``create_app(workspace, token=None, db_path=None,
viser_port=0, start_viser=True)`` over a :class:`~terrainstudio.workspace.Workspace`."""


def create_app(*args, **kwargs):
    """See :func:`terrainstudio.server.app.create_app`."""
    from .app import create_app as _create_app

    return _create_app(*args, **kwargs)


__all__ = ["create_app"]
