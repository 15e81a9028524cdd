"""The routers of the app, included by :func:`terrainstudio.server.app.create_app` in this order."""

from .attitude import router as attitude
from .cot import router as cot
from .holds import router as holds
from .holds_predict import router as holds_predict
from .jobs import router as jobs
from .labels import router as labels
from .rerun import router as rerun
from .sessions import router as sessions
from .terrain import router as terrain
from .viewer import router as viewer

ROUTERS = [sessions, jobs, labels, holds, holds_predict, rerun, viewer, cot, attitude, terrain]
ROUTER_NAMES = ["sessions", "jobs", "labels", "holds", "holds_predict", "rerun", "viewer", "cot", "attitude", "terrain"]

__all__ = ["ROUTERS", "ROUTER_NAMES"]
