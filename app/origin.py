"""Who may open the app's websocket: a page the app itself served, under a name the server answers to.

Any web page a person has open can make their browser connect to ``ws://127.0.0.1:8080`` (browsers do not apply
the same-origin policy to websockets); it sends the page's own ``Origin`` with the handshake. Without a check such a
page watches the camera and, had it the token, drives the arm. And a page on a domain that resolves to 127.0.0.1
(DNS rebinding) is, to the browser, same-origin with it.

:class:`OriginGuard` refuses a websocket handshake (HTTP 403, logged and counted) unless

- its ``Host`` header names the server by a name it answers to: for a server bound to one address, that address,
  ``localhost``, ``127.0.0.1`` or ``[::1]`` (with any port); bound to every address (``0.0.0.0``, ``::``), those
  and the names it was given (``allow_hosts``: ``--allow-host``, or this machine's own, app.network) -- any other
  name is a DNS-rebinding page's;
- and its ``Origin`` is absent (a program, not a browser page: viser's Python clients, the benches) or is the
  server's own (``http(s)://`` + that ``Host``), or is one named in ``allow`` (a reverse proxy's origin, say).

It wraps the handshake hook of the ``websockets`` server viser starts (viser 1.1 passes its static file server as
``process_request`` and offers no hook of its own); :meth:`OriginGuard.serve` patches ``websockets.asyncio.server.
serve`` for the moment viser calls it and puts it back. tests/test_origin.py connects with foreign origins to a real
server, so an upgrade that bypasses the wrap fails there.
"""

from __future__ import annotations

import http
import ipaddress
import logging
import threading
from collections.abc import Sequence
from urllib.parse import urlsplit

import websockets.asyncio.server as ws_server

from app.refusals import RefusalLog
from app.wire import Wire, WireConfig, attach

log = logging.getLogger("ajar.origin")

LOCAL_NAMES = ("localhost", "127.0.0.1", "[::1]", "::1")
WILDCARD_HOSTS = ("0.0.0.0", "::", "")
_PATCH_LOCK = threading.Lock()  # one viser server starts at a time while serve() is patched


SECURITY_HEADERS = {
    "X-Frame-Options": "DENY",
    "Content-Security-Policy": "frame-ancestors 'none'",
    "Referrer-Policy": "no-referrer",
    "X-Content-Type-Options": "nosniff",
}
"""On every HTTP response: no page may frame the app (a click-jacking page could steer the operator's clicks), the
operator URL's token never leaves in a Referer, and no file is read as another type than it is served."""


def _with_security_headers(connection, request, response):
    """``process_response``: add SECURITY_HEADERS to every response but the websocket's upgrade."""
    if response.status_code != 101:
        for name, value in SECURITY_HEADERS.items():
            response.headers[name] = value
    return response


def url_host(host: str) -> str:
    """``host`` as a URL's (and a Host header's) host: an IPv6 literal in brackets (``::1`` -> ``[::1]``), a name or
    an IPv4 address as it is."""
    bare = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        address = ipaddress.ip_address(bare)
    except ValueError:
        return host
    return f"[{bare}]" if address.version == 6 else bare


def _host_name(host_header: str) -> str:
    """'127.0.0.1:8080' -> '127.0.0.1'; '[::1]:8080' -> '[::1]' (lower case)."""
    host = host_header.strip().lower()
    if host.startswith("["):
        return host[: host.find("]") + 1] if "]" in host else host
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


class OriginGuard:
    """Checks websocket handshakes for the server bound to ``bind_host``; ``allow`` adds origins (exact strings,
    say ``https://robot.example.org``) that may connect too; ``wire``: the bounds on each websocket (app.wire)."""

    def __init__(self, bind_host: str, allow: Sequence[str] = (), wire: WireConfig | None = None,
                 allow_hosts: Sequence[str] = ()) -> None:  # fmt: skip
        for origin in allow:
            parts = urlsplit(origin)
            if parts.scheme not in ("http", "https") or not parts.netloc or parts.path not in ("", "/"):
                raise ValueError(f"--allow-origin {origin!r} is not an origin: write scheme://host[:port], no path")
        self.bind_host = bind_host
        self.allow = tuple(o.rstrip("/").lower() for o in allow)
        self.allow_hosts = tuple(url_host(h.strip().lower()) for h in allow_hosts)
        """The names a server bound to every address answers to, besides the local ones (app.network)."""
        self.refused = 0
        """Handshakes refused so far."""
        self.last_refusal = ""
        self._refusals = RefusalLog(log)
        """This guard's refusal lines, rate-limited and clipped (a refused handshake's Host and Origin are the
        client's text)."""
        self.wire = Wire(wire)
        """What each websocket may send (app.wire): installed on the server serve() starts."""
        self.site = None
        """What answers the server's plain HTTP requests before viser (set by serve: app.web.StaticSite)."""
        self._lock = threading.Lock()

    def names(self) -> tuple[str, ...]:
        """The host names a Host header may carry: the local ones, and the bound address (an IPv6 one in brackets,
        as a Host header has it) or, bound to every address, ``allow_hosts``."""
        if self.bind_host in WILDCARD_HOSTS:
            return (*LOCAL_NAMES, *self.allow_hosts)
        return (*LOCAL_NAMES, url_host(self.bind_host.lower()))

    def check(self, host_header: str | None, origin: str | None) -> str | None:
        """Why the handshake with these headers is refused; None: it may connect."""
        if not host_header:
            return "no Host header"
        if _host_name(host_header) not in self.names():
            return f"Host {host_header!r} is not a name this server answers to"
        if origin is None:
            return None  # not a browser page
        origin = origin.strip().rstrip("/").lower()
        if origin in self.allow:
            return None
        if origin in (f"http://{host_header.strip().lower()}", f"https://{host_header.strip().lower()}"):
            return None
        return f"Origin {origin!r} is not this server's ({host_header}); start with --allow-origin to admit it"

    def serve(self, port: int, site=None, **viser_kwargs):
        """A ``viser.ViserServer`` on ``bind_host``:``port`` whose websocket handshakes pass this guard and whose
        pages are ``site``'s where it has them (default: the app's, app.web.StaticSite), else viser's."""
        import viser

        from app.web import StaticSite

        original = ws_server.serve
        guard, wire = self, self.wire
        self.site = site if site is not None else StaticSite()

        def serve(handler, *args, process_request=None, **kwargs):
            return original(wire.handler(handler), *args, process_request=guard._wrap(process_request),
                            process_response=_with_security_headers, **wire.serve_kwargs(kwargs))  # fmt: skip

        with _PATCH_LOCK:
            ws_server.serve = serve
            try:
                server = viser.ViserServer(host=self.bind_host, port=port, **viser_kwargs)
            finally:
                ws_server.serve = original
        attach(server, wire)
        return server

    def _wrap(self, process_request):
        def guarded(connection, request):
            if request.headers.get("Upgrade", "").lower() == "websocket":
                reason = self.check(request.headers.get("Host"), request.headers.get("Origin"))
                if reason is not None:
                    with self._lock:
                        self.refused += 1
                        self.last_refusal = reason
                    self._refusals.warning(f"websocket handshake refused: {reason}")
                    return connection.respond(http.HTTPStatus.FORBIDDEN, f"refused: {reason}\n")
                refused = self.wire.admit(connection, request)  # the connection cap (app.wire)
                if refused is not None:
                    return refused
                return None if process_request is None else process_request(connection, request)
            site = self.site
            answer = None if site is None else site.respond(request.path, request.headers.get("Accept-Encoding", ""))
            if answer is not None:
                return answer
            return None if process_request is None else process_request(connection, request)

        return guarded
