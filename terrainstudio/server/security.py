"""HTTP hardening of the app for every mode (loopback without a token included).

One pure ASGI middleware, :class:`SecurityMiddleware`, sits outside everything else (the token
check included) and enforces, in this order:

1. **Host allow-list** (DNS rebinding): the ``Host`` header must name the bound host,
   ``localhost``, ``127.0.0.1``, ``[::1]`` or a host given with ``--allow-host`` (``*`` accepts any).
   Anything else: HTTP 400 / WebSocket close 1008. (The in-process test client's ``testserver``
   is accepted only from that client, whose scope no network peer can produce.)
2. **Origin** (cross-site requests): a state-changing request (``POST``, ``PUT``, ``PATCH``,
   ``DELETE``) whose ``Origin`` (or, without one, ``Referer``) is not the app's own origin gets 403;
   so does every WebSocket (the tab events and the viser proxy alike) whose ``Origin`` is not the
   app's own. "The app's own": an allowed host on the port of the request's ``Host``. Requests
   without either header (curl, scripts, the CLI) are not browsers' and pass; ``Origin: null``
   (sandboxed frames, ``file:`` pages) is refused.
3. **Content type**: a request with a body must declare one of the media types its route documents
   in the OpenAPI document (``application/json`` for the JSON routes, ``text/csv`` for the label
   import, ``image/png`` for the mask import); else 415. Routes without a request body refuse a
   body. The CORS-"simple" ``text/plain`` / form types that a page may send cross-site without a
   pre-flight are thereby refused everywhere.
4. **Body size**: at most ``max_body_bytes`` (default 16 MiB) per request, by ``Content-Length`` and
   by counting a streamed body; else 413.

:func:`origin_allowed` and :func:`host_allowed` are the checks, for a route that must make them
itself.

Example:
    >>> cfg = SecurityConfig.for_bind("127.0.0.1", allow_hosts=["studio.lan"])
    >>> host_allowed("localhost:8000", cfg), host_allowed("evil.example:8000", cfg)
    (True, False)
    >>> origin_allowed("http://localhost:8000", "localhost:8000", cfg)
    True
    >>> origin_allowed("http://localhost:9000", "localhost:8000", cfg)
    False
"""

from __future__ import annotations

import json
import re
import socket
from dataclasses import dataclass, field
from urllib.parse import urlsplit

__all__ = [
    "SecurityConfig",
    "SecurityMiddleware",
    "host_allowed",
    "origin_allowed",
    "websocket_origin_ok",
    "DEFAULT_MAX_BODY_BYTES",
    "LOOPBACK_HOSTS",
]

DEFAULT_MAX_BODY_BYTES = 16 * 1024 * 1024
LOOPBACK_HOSTS = ("localhost", "127.0.0.1", "::1")
UNSAFE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
_WILDCARD_BINDS = ("0.0.0.0", "::", "")


@dataclass
class SecurityConfig:
    """What the middleware allows.

    Attributes:
        allowed_hosts: host names / addresses (lower case, IPv6 without brackets) a ``Host`` header
            may name; ``"*"`` in it accepts any host.
        max_body_bytes: the largest request body accepted.
    """

    allowed_hosts: set[str] = field(default_factory=lambda: set(LOOPBACK_HOSTS))
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES

    @classmethod
    def for_bind(cls, host: str = "127.0.0.1", allow_hosts=(), max_body_bytes: int = DEFAULT_MAX_BODY_BYTES) -> "SecurityConfig":
        """The allow-list of a server bound to ``host``: that host, the loopback names and
        ``allow_hosts``; a wildcard bind (``0.0.0.0``, ``::``) adds this machine's host name and
        the addresses of its network interfaces."""
        hosts = set(LOOPBACK_HOSTS)
        h = _norm_host(host)
        if h in _WILDCARD_BINDS:
            hosts |= _machine_names()
        else:
            hosts.add(h)
        for a in allow_hosts or ():
            for part in str(a).split(","):
                if part.strip():
                    hosts.add(_norm_host(part.strip()))
        return cls(allowed_hosts=hosts, max_body_bytes=int(max_body_bytes))


def _machine_names() -> set[str]:
    """This machine's host name and the addresses of its network interfaces."""
    out: set[str] = set()
    try:
        import psutil

        for addrs in psutil.net_if_addrs().values():
            for a in addrs:
                if a.family in (socket.AF_INET, socket.AF_INET6):
                    out.add(_norm_host(a.address.split("%", 1)[0]))
    except Exception:  # noqa: BLE001 - best effort; --allow-host adds what is missing
        pass
    try:
        name = socket.gethostname()
        out.add(name.lower())
        out.add(socket.getfqdn(name).lower())
        for info in socket.getaddrinfo(name, None):
            out.add(_norm_host(info[4][0]))
    except OSError:
        pass
    return out


def _norm_host(h: str) -> str:
    return h.strip().strip("[]").lower().rstrip(".")


def _split_host_port(value: str, default_port: int | None) -> tuple[str, int | None] | None:
    """``(host, port)`` of a ``Host`` header value (None when malformed)."""
    value = value.strip()
    if not value or any(c in value for c in "/@?# \t"):
        return None
    if value.startswith("["):
        end = value.find("]")
        if end < 0:
            return None
        host, rest = value[1:end], value[end + 1:]
        if rest and not rest.startswith(":"):
            return None
        port = rest[1:] if rest else ""
    elif value.count(":") == 1:
        host, port = value.split(":")
    elif ":" in value:
        return None  # a bare IPv6 address without brackets
    else:
        host, port = value, ""
    if port:
        if not port.isdigit() or not 0 < int(port) < 65536:
            return None
        return _norm_host(host), int(port)
    return _norm_host(host), default_port


def host_allowed(host_header: str | None, cfg: SecurityConfig) -> bool:
    """True when the ``Host`` header value names an allowed host."""
    if "*" in cfg.allowed_hosts:
        return True
    if not host_header:
        return False
    hp = _split_host_port(host_header, None)
    return hp is not None and hp[0] in cfg.allowed_hosts


def origin_allowed(origin: str, host_header: str | None, cfg: SecurityConfig) -> bool:
    """True when ``origin`` (an ``Origin`` header or a ``Referer`` URL) is the app's own: an
    http(s) origin on an allowed host, on the port of the request's ``Host`` header."""
    if not origin or origin.strip().lower() == "null":
        return False
    try:
        u = urlsplit(origin.strip())
        scheme = u.scheme.lower()
        if scheme not in ("http", "https") or not u.netloc or "@" in u.netloc:
            return False
        default = 443 if scheme == "https" else 80
        o = _split_host_port(u.netloc, default)
        h = _split_host_port(host_header or "", default)
    except ValueError:
        return False
    if o is None or h is None:
        return False
    if o[1] != h[1]:
        return False
    return o[0] == h[0] or o[0] in cfg.allowed_hosts or "*" in cfg.allowed_hosts


def _headers(scope) -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in scope.get("headers", []):
        out.setdefault(k.decode("latin-1").lower(), v.decode("latin-1"))
    return out


def _is_test_client(scope, host: str | None) -> bool:
    client = scope.get("client") or ("",)
    return client[0] == "testclient" and (host or "").split(":")[0] == "testserver"


def websocket_origin_ok(scope, cfg: SecurityConfig) -> tuple[bool, str]:
    """``(ok, reason)`` of a WebSocket scope: an allowed Host and, when an ``Origin`` is given, the
    app's own (every browser sends one on a WebSocket)."""
    h = _headers(scope)
    host = h.get("host")
    if not (host_allowed(host, cfg) or _is_test_client(scope, host)):
        return False, f"host: expected one of the allowed hosts, found {host!r}"
    origin = h.get("origin")
    if origin is not None and not origin_allowed(origin, host, cfg):
        return False, f"origin: expected this app's own origin, found {origin!r}"
    return True, ""


# ------------------------------------------------------------------------------ content types
def _media_type(value: str | None) -> str:
    return (value or "").split(";", 1)[0].strip().lower()


class _RouteTypes:
    """Documented request media types per (method, path template), read from the app's OpenAPI
    document (so a new route is covered by what it declares)."""

    _PARAM = re.compile(r"\{[^}/]+\}")

    def __init__(self, app):
        self.app = app
        self._table: list[tuple[str, re.Pattern, int, frozenset[str]]] | None = None

    def table(self) -> list[tuple[str, re.Pattern, int, frozenset[str]]]:
        if self._table is None:
            doc = self.app.openapi()
            t = []
            for path, ops in (doc.get("paths") or {}).items():
                parts = self._PARAM.split(path)
                rx = re.compile("[^/]+".join(re.escape(p) for p in parts) + r"\Z")
                for method, op in ops.items():
                    content = ((op or {}).get("requestBody") or {}).get("content") or {}
                    t.append((method.upper(), rx, len(parts) - 1, frozenset(k.lower() for k in content)))
            t.sort(key=lambda r: r[2])  # the most literal template first
            self._table = t
        return self._table

    def allowed(self, scope) -> frozenset[str] | None:
        """The media types the route documents (empty: it takes no body); None when no route of the
        OpenAPI document matches (the router answers 404 / 405 itself)."""
        method, path = scope.get("method", "GET").upper(), scope.get("path", "")
        for m, rx, _, types in self.table():
            if m == method and rx.match(path):
                return types
        return None


# ------------------------------------------------------------------------------ middleware
async def _send_json(send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


class SecurityMiddleware:
    """Pure ASGI middleware: Host allow-list, Origin / Referer, content types, body size (HTTP and
    WebSocket scopes); see the module docstring."""

    def __init__(self, app, config: SecurityConfig | None = None, fastapi_app=None):
        self.app = app
        self.cfg = config or SecurityConfig()
        self.types = _RouteTypes(fastapi_app) if fastapi_app is not None else None

    async def __call__(self, scope, receive, send):
        kind = scope["type"]
        if kind == "websocket":
            ok, why = websocket_origin_ok(scope, self.cfg)
            if not ok:
                msg = await receive()
                if msg.get("type") == "websocket.connect":
                    await send({"type": "websocket.close", "code": 1008, "reason": why[:120]})
                return
            return await self.app(scope, receive, send)
        if kind != "http":
            return await self.app(scope, receive, send)
        h = _headers(scope)
        host = h.get("host")
        if not (host_allowed(host, self.cfg) or _is_test_client(scope, host)):
            return await _send_json(send, 400, f"host: expected one of the allowed hosts (the bound host, localhost, "
                                               f"127.0.0.1, [::1], --allow-host), found {host!r}")
        method = scope.get("method", "GET").upper()
        if method in UNSAFE_METHODS:
            origin = h.get("origin")
            if origin is not None:
                if not origin_allowed(origin, host, self.cfg):
                    return await _send_json(send, 403, f"origin: expected this app's own origin for a {method}, found {origin!r}")
            elif "referer" in h and not origin_allowed(h["referer"], host, self.cfg):
                return await _send_json(send, 403, f"referer: expected a page of this app for a {method}, found {h['referer'][:200]!r}")
        length = h.get("content-length")
        chunked = "chunked" in h.get("transfer-encoding", "").lower()
        if length is not None:
            if not length.strip().isdigit():
                return await _send_json(send, 400, f"content-length: expected a byte count, found {length[:40]!r}")
            if int(length) > self.cfg.max_body_bytes:
                return await _send_json(send, 413, f"body: expected at most {self.cfg.max_body_bytes} bytes, found {int(length)}")
        has_body = chunked or (length is not None and int(length) > 0)
        if has_body and self.types is not None:
            allowed = self.types.allowed(scope)
            if allowed is not None:
                mt = _media_type(h.get("content-type"))
                if not allowed:
                    return await _send_json(send, 415, f"content-type: this route takes no request body, found a {mt or 'untyped'} body")
                if mt not in allowed:
                    return await _send_json(send, 415, f"content-type: expected {' or '.join(sorted(allowed))}, found {mt or 'none'!r}")
        if chunked and length is None:  # a streamed body: read it (up to the limit), then replay it
            chunks, seen = [], 0
            while True:
                msg = await receive()
                if msg.get("type") != "http.request":
                    break
                seen += len(msg.get("body", b""))
                if seen > self.cfg.max_body_bytes:
                    return await _send_json(send, 413, f"body: expected at most {self.cfg.max_body_bytes} bytes, found more")
                chunks.append(msg.get("body", b""))
                if not msg.get("more_body", False):
                    break
            replay = [{"type": "http.request", "body": b"".join(chunks), "more_body": False}]

            async def replay_receive():
                return replay.pop() if replay else await receive()

            return await self.app(scope, replay_receive, send)
        return await self.app(scope, receive, send)
