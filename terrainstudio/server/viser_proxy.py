"""Proxy of the in-process viser server (bound to 127.0.0.1) through the FastAPI app.

* ``GET /viser/<tab>/`` and ``/viser/<tab>/<path>`` -> ``http://127.0.0.1:<viser>/<path>`` (httpx);
* WebSocket ``/viser/<tab>`` -> ``ws://127.0.0.1:<viser>/tab/<tab>`` (``websockets``), bytes and
  text frames pumped both ways, the viser subprotocol (its version check) passed through.

The proxy sits behind the app's token middleware, so a remote browser reaches viser only with
the token, while viser itself (whose WebSocket checks no Origin) stays on loopback. The viser
client derives its WebSocket URL from its page URL (query dropped, trailing ``/`` removed), so an
iframe at ``/viser/<tab>/`` connects to ``/viser/<tab>`` without any configuration.
"""

from __future__ import annotations

import asyncio
import logging

import httpx
from fastapi import APIRouter, HTTPException, WebSocket
from fastapi.responses import Response
from starlette.websockets import WebSocketDisconnect

from .deps import State
from .viewer import check_tab_id, tab_path

__all__ = ["router"]

log = logging.getLogger("terrainstudio.viser_proxy")

router = APIRouter(tags=["viewer"])

_HOP = {"connection", "keep-alive", "transfer-encoding", "content-length", "content-encoding"}


def _viz(state):
    if state.viz is None:
        raise HTTPException(503, "the 3D viewer (viser) is not running in this server")
    return state.viz


@router.get("/viser/{tab_id}/{path:path}", include_in_schema=False)
async def viser_http(tab_id: str, path: str, state: State):
    """The viser client page and assets."""
    try:
        check_tab_id(tab_id)
    except ValueError as exc:
        raise HTTPException(400, str(exc)) from None
    viz = _viz(state)
    if ".." in path.split("/"):
        raise HTTPException(400, "path: '..' is not allowed")
    url = f"http://127.0.0.1:{viz.port}/{path}"
    async with httpx.AsyncClient(timeout=10.0) as client:
        r = await client.get(url, headers={"Accept-Encoding": "identity"})
    headers = {k: v for k, v in r.headers.items() if k.lower() not in _HOP}
    headers["Cache-Control"] = "no-cache"
    return Response(r.content, status_code=r.status_code, headers=headers)


@router.websocket("/viser/{tab_id}")
async def viser_ws(websocket: WebSocket, tab_id: str, state: State):
    """The viser WebSocket of one tab."""
    import websockets

    try:
        check_tab_id(tab_id)
    except ValueError:
        await websocket.close(code=1008)
        return
    if state.viz is None:
        await websocket.close(code=1011)
        return
    protos = [p.strip() for p in websocket.headers.get("sec-websocket-protocol", "").split(",") if p.strip()]
    url = f"ws://127.0.0.1:{state.viz.port}{tab_path(tab_id)}"
    try:
        upstream = await websockets.connect(url, subprotocols=protos or None, max_size=None, compression=None,
                                            open_timeout=10, ping_interval=None)
    except Exception as exc:
        log.error("viser upstream connect failed: %s", exc)
        await websocket.close(code=1011)
        return
    await websocket.accept(subprotocol=upstream.subprotocol)

    async def down():  # viser -> browser
        try:
            async for msg in upstream:
                if isinstance(msg, bytes):
                    await websocket.send_bytes(msg)
                else:
                    await websocket.send_text(msg)
        except Exception:
            pass

    async def up():  # browser -> viser
        try:
            while True:
                msg = await websocket.receive()
                if msg["type"] == "websocket.disconnect":
                    break
                if msg.get("bytes") is not None:
                    await upstream.send(msg["bytes"])
                elif msg.get("text") is not None:
                    await upstream.send(msg["text"])
        except (WebSocketDisconnect, Exception):
            pass

    tasks = [asyncio.create_task(down()), asyncio.create_task(up())]
    await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    for t in tasks:
        t.cancel()
    await upstream.close()
    try:
        await websocket.close()
    except Exception:
        pass
