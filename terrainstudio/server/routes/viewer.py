"""Per-tab 3D view: state, server-side scene summary, click picking, event WebSocket, viser proxy."""

from __future__ import annotations

import asyncio
import json
import time

from fastapi import APIRouter, HTTPException, Query, Request, WebSocket
from pydantic import BaseModel, ConfigDict
from starlette.websockets import WebSocketDisconnect

from terrainstudio.workspace.errors import TooMany

from ..deps import State
from ..state import ServerState
from ..viewer import TabPatchIn
from ..viser_proxy import router as proxy_router

router = APIRouter(tags=["viewer"])
router.include_router(proxy_router)


class PickIn(BaseModel):
    """A ray in the world frame."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"origin": [0, 0, 10], "direction": [0, 0, -1]}]})

    origin: tuple[float, float, float]
    direction: tuple[float, float, float]


def _viz(st: ServerState):
    if st.viz is None:
        raise HTTPException(503, "the 3D viewer (viser) is not running in this server")
    return st.viz


def _tab_json(t) -> dict:
    return {
        "tab_id": t.id,
        "state": t.state.to_json(),
        "connected": t.client is not None,
        "version": t.version,
        "applied_version": t.applied_version,
        "error": t.error,
    }


def _existing_tab(viz, tab_id: str):
    """The tab's state; 400 for a malformed tab id, 404 for an unknown one."""
    try:
        return viz.tab(tab_id, create=False)
    except ValueError as exc:
        raise HTTPException(400, str(exc)) from None
    except KeyError as exc:
        raise HTTPException(404, str(exc)) from None


def _client(conn) -> str:
    return conn.client.host if conn.client is not None else ""


def _set(viz, tab_id: str, patch, wait: float | None, owner: str):
    try:
        return viz.set_state(tab_id, patch, wait=wait, owner=owner)
    except IndexError as exc:
        raise HTTPException(404, str(exc)) from None
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None


@router.put("/api/tabs/{tab_id}")
def put_tab_state(
    tab_id: str,
    body: TabPatchIn,
    st: State,
    request: Request,
    wait: float = Query(0.0, ge=0.0, le=30.0, description="seconds to wait until the scene shows this state"),
) -> dict:
    """Change what tab ``tab_id`` shows (fields: session_id, frame, layers {name: {visible, opacity}},
    color_mode height|error, robot_map, contact_tol, show_robot, show_solver, show_trajectories,
    show_lidar, show_camera). Unknown fields -> 422, frame out of range -> 404."""
    t = _set(_viz(st), tab_id, body.patch(), wait or None, _client(request))
    return _tab_json(t)


@router.get("/api/tabs/{tab_id}")
def get_tab_state(tab_id: str, st: State) -> dict:
    viz = _viz(st)
    t = _existing_tab(viz, tab_id)
    return _tab_json(t)


@router.get("/api/tabs/{tab_id}/scene")
def get_tab_scene(tab_id: str, st: State, wait: float = Query(0.0, ge=0.0, le=30.0)) -> dict:
    """What the tab's viser scene holds now (server side): frame, keyframe, each map node (pose,
    visibility, opacity, geometry checksum), the robot at the ground-truth pose (collision and
    contact counts), the solver robot, lidar and camera nodes, the last update time."""
    viz = _viz(st)
    t = _existing_tab(viz, tab_id)
    if wait:
        viz.wait_applied(tab_id, None, wait)
    return {**_tab_json(t), "scene": t.summary, "last_click": t.last_click,
            "timings_ms": t.timings_ms[-50:]}


@router.post("/api/tabs/{tab_id}/pick")
def pick(tab_id: str, body: PickIn, st: State) -> dict:
    """Intersect a ray (world frame) with the tab's visible maps, like a click in the 3D view; returns
    the cell under the hit: x, y and every layer's value of every map."""
    viz = _viz(st)
    o, d = list(body.origin), list(body.direction)
    try:
        rep = viz.click(tab_id, o, d)
    except KeyError as exc:
        raise HTTPException(404, str(exc)) from None
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None
    if rep is None:
        raise HTTPException(404, "the ray hits no visible map (or the tab's viewer is not connected)")
    return rep


@router.websocket("/api/tabs/{tab_id}/events")
async def tab_events(websocket: WebSocket, tab_id: str, st: State):
    """Tab event stream. Send ``{"type": "state", "patch": {...}}`` to change the state (as PUT);
    receive ``{"type": "applied", frame, update_ms}``, ``{"type": "click", report}``,
    ``{"type": "job", job}`` and ``{"type": "error", detail}``."""
    viz = st.viz
    await websocket.accept()
    if viz is None:
        await websocket.send_json({"type": "error", "detail": "the 3D viewer is not running"})
        await websocket.close()
        return
    try:
        t = viz.tab(tab_id, owner=_client(websocket))
    except (ValueError, TooMany) as exc:
        await websocket.send_json({"type": "error", "detail": str(exc)})
        await websocket.close(code=1008)
        return
    last = t.seq
    loop = asyncio.get_running_loop()

    async def pump_out():
        nonlocal last
        while True:
            def wait_new():
                t.last_seen = time.time()  # a tab with an open event stream is in use (never expires)
                with t.cond:
                    if t.seq == last:
                        t.cond.wait(1.0)
                    return [e for e in t.events if e[0] > last]
            evs = await loop.run_in_executor(None, wait_new)
            for seq, ev in evs:
                await websocket.send_text(json.dumps(ev, default=float))
                last = seq

    out = asyncio.create_task(pump_out())
    try:
        while True:
            msg = await websocket.receive()
            if msg["type"] == "websocket.disconnect":
                break
            try:
                if msg.get("text") is None:
                    raise ValueError("message: expected a JSON text frame, found a binary frame")
                data = json.loads(msg["text"])
                if not isinstance(data, dict) or data.get("type") != "state":
                    raise ValueError(f"type: expected 'state', found {data.get('type') if isinstance(data, dict) else data!r}")
                patch = data.get("patch", {})
                owner = _client(websocket)
                await loop.run_in_executor(None, lambda: viz.set_state(tab_id, patch, owner=owner))
            except Exception as exc:  # a bad message answers an error, never closes the stream
                await websocket.send_json({"type": "error", "detail": str(exc)})
    except WebSocketDisconnect:
        pass
    finally:
        out.cancel()
