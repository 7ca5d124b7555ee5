"""The app's own web assets (the repository's top-level ``static/``), served by the viser server beside viser's page.

viser 1.1 serves its built client from the same port as its websocket, through the ``process_request`` hook of the
``websockets`` server (app.origin wraps that hook). :class:`StaticSite` answers before viser does:

- ``GET /`` and ``/index.html``: viser's page with the app's stylesheet, script and icon linked in its head
  (``static/ajar.css``: the state banner, the status table; ``static/ajar.js``: the stream's age; ``static/ajar.svg``);
- ``GET /ajar/<file>``: a file of ``static/`` (only names listed there, no sub-folders);
- ``GET /ajar/time``: the server's clock [s since the epoch] as text, so a page on another machine can tell the age
  of a frame the server stamped (static/ajar.js).

Everything else falls through to viser.
"""

from __future__ import annotations

import gzip
import http
import time
from pathlib import Path

from websockets.datastructures import Headers
from websockets.http11 import Response

STATIC = Path(__file__).resolve().parent.parent / "static"
"""The app's web assets (installed beside the app package: pyproject.toml lists static/ as package data)."""
PREFIX = "/ajar/"
HEAD_TAGS = (
    '<link rel="stylesheet" href="/ajar/ajar.css">'
    '<link rel="icon" type="image/svg+xml" href="/ajar/ajar.svg">'
    '<script src="/ajar/ajar.js"></script>'
)
"""Linked at the end of the head. ajar.js is a classic script, run as the page parses: before viser's module (which
is deferred) reads the page's query string (see its pinned resolution)."""
TYPES = {".css": "text/css; charset=utf-8", ".js": "application/javascript; charset=utf-8", ".svg": "image/svg+xml",
         ".html": "text/html; charset=utf-8", ".png": "image/png"}  # fmt: skip


def _response(status: http.HTTPStatus, body: bytes, content_type: str, gzipped: bool = False) -> Response:
    headers = Headers({"Content-Type": content_type, "Content-Length": str(len(body)), "Cache-Control": "no-cache",
                       "Content-Encoding": "gzip" if gzipped else "identity"})  # fmt: skip
    return Response(status.value, status.phrase, headers, body)


class StaticSite:
    """Answers the requests above; ``static``: the folder of assets, ``index``: viser's page."""

    def __init__(self, static: Path = STATIC, index: Path | None = None) -> None:
        if index is None:
            import viser

            index = Path(viser.__file__).parent / "client" / "build" / "index.html"
        if not static.is_dir():
            raise FileNotFoundError(f"the app's web assets are missing: no folder {static} (a broken install?)")
        if not index.is_file():
            raise FileNotFoundError(f"viser's page is missing: no {index} (reinstall viser)")
        page = index.read_text(encoding="utf-8")
        if "</head>" not in page:
            raise ValueError(f"{index} has no </head> to link the app's assets into")
        self.index = page.replace("</head>", HEAD_TAGS + "</head>", 1).encode()
        self.index_gzip = gzip.compress(self.index)  # viser's page is ~0.8 MB, a sixth of it gzipped
        self.files = {p.name: p for p in static.iterdir() if p.is_file() and p.suffix in TYPES}
        """Served names -> files (read at each request: an edited stylesheet shows on reload)."""
        self.served = 0
        """Requests answered so far."""

    def respond(self, path: str, accept_encoding: str = "") -> Response | None:
        """The response to ``GET path`` (query string and all), or None to let viser answer; ``accept_encoding``:
        the request's Accept-Encoding header."""
        path = path.partition("?")[0]
        if path in ("/", "/index.html"):
            self.served += 1
            if "gzip" in accept_encoding:
                return _response(http.HTTPStatus.OK, self.index_gzip, TYPES[".html"], gzipped=True)
            return _response(http.HTTPStatus.OK, self.index, TYPES[".html"])
        if not path.startswith(PREFIX):
            return None
        name = path[len(PREFIX) :]
        self.served += 1
        if name == "time":
            return _response(http.HTTPStatus.OK, f"{time.time():.4f}".encode(), "text/plain")
        file = self.files.get(name)
        if file is None:
            return _response(http.HTTPStatus.NOT_FOUND, f"no asset {name!r}\n".encode(), "text/plain")
        return _response(http.HTTPStatus.OK, file.read_bytes(), TYPES[file.suffix])
