"""Token authentication for every HTTP request and WebSocket of the app.

When the app has a token (always when bound to anything but loopback), a request is let through
only if it carries the token in one of:

* the ``Authorization: Bearer <token>`` header (what ``web/app.js`` sends with ``fetch``),
* the ``X-TerrainStudio-Token`` header,
* the ``token`` query parameter (the URL printed at start; a request authenticated this way also
  gets the ``ts_token`` cookie, so images, the viser iframe and WebSockets of that browser work),
* the ``ts_token`` cookie.

Anything else gets ``401`` (HTTP, a JSON body) or a WebSocket close with code 1008 before accept.
Comparison is constant-time (:func:`hmac.compare_digest`).
"""

from __future__ import annotations

import hmac
import json
from http.cookies import SimpleCookie
from urllib.parse import parse_qs

__all__ = ["TokenAuthMiddleware", "COOKIE_NAME", "is_loopback"]

COOKIE_NAME = "ts_token"


def is_loopback(host: str) -> bool:
    """True for hosts that only the local machine can reach."""
    h = host.strip("[]").lower()
    return h in ("localhost", "::1") or h.startswith("127.")


def _token_from_scope(scope) -> tuple[str | None, bool]:
    """``(token, from_query)`` presented by a request scope."""
    headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
    auth = headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip(), False
    if "x-terrainstudio-token" in headers:
        return headers["x-terrainstudio-token"].strip(), False
    qs = parse_qs(scope.get("query_string", b"").decode("latin-1"))
    if "token" in qs:
        return qs["token"][0], True
    if "cookie" in headers:
        c = SimpleCookie()
        try:
            c.load(headers["cookie"])
        except Exception:
            return None, False
        if COOKIE_NAME in c:
            return c[COOKIE_NAME].value, False
    return None, False


class TokenAuthMiddleware:
    """Pure ASGI middleware (covers HTTP and WebSocket scopes)."""

    def __init__(self, app, token: str):
        if not token:
            raise ValueError("token: expected a non-empty string, found an empty one")
        self.app = app
        self.token = token

    def _ok(self, presented: str | None) -> bool:
        return presented is not None and hmac.compare_digest(presented.encode(), self.token.encode())

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        presented, from_query = _token_from_scope(scope)
        if not self._ok(presented):
            if scope["type"] == "websocket":
                msg = await receive()  # websocket.connect
                if msg.get("type") == "websocket.connect":
                    await send({"type": "websocket.close", "code": 1008, "reason": "token required"})
                return
            body = json.dumps(
                {"detail": "a valid token is required: pass ?token=..., an 'Authorization: Bearer' header or the ts_token cookie"}
            ).encode()
            await send(
                {
                    "type": "http.response.start",
                    "status": 401,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())],
                }
            )
            await send({"type": "http.response.body", "body": body})
            return
        if scope["type"] == "http" and from_query:
            cookie = f"{COOKIE_NAME}={self.token}; Path=/; HttpOnly; SameSite=Strict".encode()

            async def send_with_cookie(message):
                if message["type"] == "http.response.start":
                    message = dict(message)
                    message["headers"] = list(message.get("headers", [])) + [(b"set-cookie", cookie)]
                await send(message)

            return await self.app(scope, receive, send_with_cookie)
        return await self.app(scope, receive, send)
