"""What each websocket may put on the server: connections counted at the handshake, messages bounded in size and
rate, camera reports coalesced, and Stop taken out of the line.

viser 1.1 reads each connection's messages on its event loop and runs the app's plain callbacks on one shared pool
of threads, in arrival order. A page that floods (tens of thousands of camera reports in seconds, from a few
connections) queued work there faster than it ran, and a Stop pressed meanwhile waited its turn: the arm halted a
second after the press. And viser takes messages of up to 50 MB, decoded on the event loop, and counts a browser
only once it has reported its camera, so any number of silent sockets got the whole stream.

:class:`Wire` sits between the ``websockets`` server viser starts and viser's handler (``app.origin.OriginGuard.serve``
installs it; viser offers no hook of its own):

- **at the handshake**: at most ``max_connections`` websockets at once, the last ``token_slots`` kept for a page
  with the operator token (16 scripted watchers cannot lock the operator out); the rest are refused with HTTP 503;
- **the frame**: a message over ``max_message_bytes`` closes its connection (code 1009) before it is read whole;
  ``websockets`` buffers at most ``queue_frames`` frames per connection;
- **the first camera report** must come within ``first_camera_s``: viser's page sends it at once, a socket that
  does not is closed;
- **the rate**: each connection is read no faster than its token bucket allows (``watcher_rate`` messages a second
  without the operator token, ``operator_rate`` with it, after a burst). Past it the wire stops reading that socket:
  the flood waits in the kernel and then in its sender, and costs the server nothing. Reading a flood and dropping it
  kept the event loop busy, and through the GIL every other thread: the controller took half a second to see a Stop;
- **each message**, read on the event loop before viser sees it: one that is not a msgpack map with a type is
  dropped (viser's reader raised on it and closed the connection); Stop -- the button or its command palette entry,
  registered with :meth:`Wire.urgent` -- runs at once on the wire's own thread and goes no further (the app's Stop,
  ``sim.cell.Cell.stop``, then holds the robot itself, not waiting for the controller); a camera report
  is held while the connection's last one is under ``1 / camera_hz`` s old and replaced by a newer one (the latest
  is always delivered).

Dropped messages, throttled connections and refused handshakes are counted (:attr:`Wire.dropped`,
:attr:`Wire.throttles`, :attr:`Wire.refused`) and logged through a rate-limited log (app.refusals).
tests/test_wire.py speaks to a real server.
"""

from __future__ import annotations

import asyncio
import http
import logging
import queue
import secrets
import threading
import time
import urllib.parse
import weakref
from collections.abc import Callable
from dataclasses import dataclass

import msgspec

from app.operators import MAX_CLIENTS
from app.refusals import RefusalLog

log = logging.getLogger("ajar.wire")

CAMERA_MESSAGE = "ViewerCameraMessage"
URGENT_MESSAGES = ("GuiUpdateMessage", "CommandTriggerMessage")
"""The message types a Stop arrives as: the button's update, the command palette's (the space bar's) trigger."""


@dataclass(frozen=True)
class WireConfig:
    """Bounds on what one websocket may send."""

    max_message_bytes: int = 64 * 1024
    """[bytes] a longer message closes its connection (the app's are a few hundred bytes)."""
    queue_frames: int = 16
    """Frames ``websockets`` buffers per connection before it stops reading the socket (its ``max_queue``)."""
    max_connections: int = MAX_CLIENTS
    """Websockets open at once."""
    token_slots: int = 1
    """Of those, kept for pages with the operator token."""
    first_camera_s: float = 5.0
    """[s] a connection that has not reported its camera by then is closed."""
    camera_hz: float = 30.0
    """[Hz] camera reports taken per connection (the latest wins)."""
    watcher_rate: float = 60.0
    """[messages/s] read from a connection without the operator token (a page dragging its view sends 60) ..."""
    watcher_burst: int = 120
    """... beyond a burst of this many."""
    operator_rate: float = 300.0
    """[messages/s] and from one with it ..."""
    operator_burst: int = 600
    """... beyond a burst of this many."""

    def __post_init__(self) -> None:
        if not (self.max_message_bytes >= 1024 and self.queue_frames >= 1 and 0 <= self.token_slots
                < self.max_connections and self.first_camera_s > 0 and self.camera_hz > 0 and self.watcher_rate > 0
                and self.watcher_burst >= 1 and self.operator_rate > 0 and self.operator_burst >= 1):  # fmt: skip
            raise ValueError(f"WireConfig out of range (see its docstring): {self}")


class _Bucket:
    """A token bucket: ``rate`` tokens a second, at most ``burst`` saved."""

    def __init__(self, rate: float, burst: int) -> None:
        self.rate, self.burst = rate, float(burst)
        self.tokens, self.at = float(burst), time.monotonic()

    def take(self) -> bool:
        now = time.monotonic()
        self.tokens = min(self.burst, self.tokens + (now - self.at) * self.rate)
        self.at = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True

    async def wait(self) -> bool:
        """Take a token, first sleeping until there is one; True when it had to wait."""
        waited = False
        while not self.take():
            waited = True
            await asyncio.sleep(max(1e-3, (1.0 - self.tokens) / self.rate))
        return waited


class _Connection:
    """A ``websockets`` server connection as viser's handler sees it: the same object, but its ``recv`` hands over
    only what the wire lets through."""

    def __init__(self, inner, wire: Wire, has_token: bool) -> None:
        self._inner, self._wire, self.has_token = inner, wire, has_token
        c = wire.config
        rate, burst = (c.operator_rate, c.operator_burst) if has_token else (c.watcher_rate, c.watcher_burst)
        self._bucket = _Bucket(rate, burst)
        self.saw_camera = False
        self._camera: bytes | None = None  # the newest camera report held back
        self._camera_due = 0.0  # [s, monotonic] when the next camera report may go

    def __getattr__(self, name: str):
        return getattr(self._inner, name)

    async def recv(self, *args, **kwargs):
        """The next message viser may handle (bytes)."""
        interval = 1.0 / self._wire.config.camera_hz
        while True:
            if self._camera is not None:
                wait = self._camera_due - time.monotonic()
                if wait <= 0:
                    raw, self._camera, self._camera_due = self._camera, None, time.monotonic() + interval
                    return raw
                try:
                    raw = await asyncio.wait_for(self._read(), wait)  # cancelling recv loses no data
                except TimeoutError:
                    continue
            else:
                raw = await self._read()
            kind = self._wire.screen(self, raw)
            if kind is None:
                continue
            if kind == CAMERA_MESSAGE:
                self.saw_camera = True
                if time.monotonic() < self._camera_due or self._camera is not None:
                    self._camera = raw  # the older one held back is dropped: only the latest pose matters
                    continue
                self._camera_due = time.monotonic() + interval
            return raw

    async def _read(self):
        """The next frame, read no faster than the connection's rate: past it, the wire stops reading, so the
        sender's backlog waits in the kernel (and then in the sender) and costs the server nothing -- reading and
        dropping a flood kept the event loop, and with it every thread, busy."""
        if await self._bucket.wait():
            self._wire.throttled(self)
        return await self._inner.recv()


class Wire:
    """The bounds of ``config`` on one viser server's websockets. The app gives it the operator token
    (:meth:`set_token`: a handshake whose query carries it may take the kept slots, and is read at the operator's
    rate) and its Stop controls (:meth:`urgent`)."""

    def __init__(self, config: WireConfig | None = None) -> None:
        self.config = config if config is not None else WireConfig()
        self.refused = 0
        """Handshakes refused for the connection cap."""
        self.dropped = 0
        """Messages dropped as malformed."""
        self.throttles = 0
        """Times a connection's reading waited for its rate."""
        self.closed_silent = 0
        """Connections closed for not reporting their camera in time."""
        self._token: str | None = None
        self._urgent: dict[str, Callable[[int | None], None]] = {}
        self._live: set[_Connection] = set()
        self._opening: dict[int, float] = {}  # id(connection) -> when its handshake was admitted
        self._lock = threading.Lock()
        self._refusals = RefusalLog(log)
        self._server = lambda: None  # a weak reference to the viser server (attach): to name a client's id
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._runner: threading.Thread | None = None

    # ------------------------------------------------------------------------------------------------ the app's
    def set_token(self, token: str) -> None:
        """The operator token: a handshake carrying it may use the slots kept for it, and gets the operator's rate."""
        self._token = token

    def urgent(self, uuid: str, action: Callable[[int | None], None]) -> None:
        """Run ``action(client_id)`` on the wire's own thread as soon as a press of the control ``uuid`` (a button's
        ``value: true``, or a command's trigger) is read, from any connection, never behind queued work; the press
        goes no further."""
        self._urgent[uuid] = action
        with self._lock:
            if self._runner is None:
                self._runner = threading.Thread(target=self._run_urgent, name="ajar-urgent", daemon=True)
                self._runner.start()

    def close(self) -> None:
        """End the urgent thread (the server is gone)."""
        self._jobs.put(None)

    @property
    def connections(self) -> int:
        """Websockets open now, and handshakes admitted but not yet open."""
        with self._lock:
            return len(self._live) + len(self._opening)

    # ------------------------------------------------------------------------------------------------ websockets'
    def serve_kwargs(self, kwargs: dict) -> dict:
        """``websockets.serve``'s keyword arguments with this wire's frame bounds."""
        return {**kwargs, "max_size": self.config.max_message_bytes, "max_queue": self.config.queue_frames}

    def _token_in(self, path: str) -> bool:
        if self._token is None:
            return False
        given = urllib.parse.parse_qs(urllib.parse.urlsplit(path).query).get("token", [""])[0]
        return secrets.compare_digest(given.encode(), self._token.encode())

    def admit(self, connection, request):
        """At the handshake (``process_request``): None to go on, or the HTTP 503 that refuses it."""
        c = self.config
        token = self._token_in(request.path)
        now = time.monotonic()
        with self._lock:
            for key, at in list(self._opening.items()):  # a handshake that never completed
                if now - at > 30.0:
                    del self._opening[key]
            open_now = len(self._live) + len(self._opening)
            cap = c.max_connections if token else c.max_connections - c.token_slots
            if open_now < cap:
                self._opening[id(connection)] = now
                return None
            self.refused += 1
        self._refusals.warning(f"websocket refused: {open_now} open, at most {cap} "
                               + ("(with the token)" if token else "without the operator token"))  # fmt: skip
        return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "refused: too many connections\n")

    def handler(self, inner):
        """Wrap viser's connection handler."""

        async def handle(connection) -> None:
            wrapped = _Connection(connection, self, self._token_in(connection.request.path))
            with self._lock:
                self._opening.pop(id(connection), None)
                self._live.add(wrapped)
            watch = asyncio.ensure_future(self._watch_camera(wrapped))
            try:
                await inner(wrapped)
            finally:
                watch.cancel()
                with self._lock:
                    self._live.discard(wrapped)

        return handle

    async def _watch_camera(self, connection: _Connection) -> None:
        await asyncio.sleep(self.config.first_camera_s)
        if not connection.saw_camera:
            with self._lock:
                self.closed_silent += 1
            self._refusals.warning(f"websocket closed: no camera report in {self.config.first_camera_s:.0f} s")
            await connection._inner.close(1008, "no camera report")

    # ------------------------------------------------------------------------------------------------ messages
    def screen(self, connection: _Connection, raw) -> str | None:
        """The type of message ``raw`` if it goes on to viser; None once it is dropped or taken here."""
        try:
            mapping = msgspec.msgpack.decode(raw) if isinstance(raw, bytes) else None
        except msgspec.DecodeError:
            mapping = None
        kind = mapping.get("type") if isinstance(mapping, dict) else None
        if not isinstance(kind, str):
            self._drop(connection, "not a msgpack map with a type")
            return None
        if kind == CAMERA_MESSAGE:
            return kind
        if kind in URGENT_MESSAGES:
            action = self._urgent.get(mapping.get("uuid")) if isinstance(mapping.get("uuid"), str) else None
            updates = mapping.get("updates")
            pressed = kind == "CommandTriggerMessage" or (isinstance(updates, dict) and updates == {"value": True})
            if action is not None and pressed:
                self._jobs.put((action, connection))
                return None
        return kind

    def throttled(self, connection: _Connection) -> None:
        """``connection`` sent faster than its rate: its reading waited."""
        with self._lock:
            self.throttles += 1
        self._refusals.warning(f"client {self._client_id(connection)} sends faster than its rate: reading it slower")

    def _drop(self, connection: _Connection, why: str) -> None:
        with self._lock:
            self.dropped += 1
        self._refusals.warning(f"message dropped from client {self._client_id(connection)}: {why}")

    def _client_id(self, connection: _Connection) -> int | None:
        """viser's id of ``connection``'s client (None before viser has one)."""
        server = self._server()
        live = getattr(getattr(server, "_websock_server", None), "_live_connections", {})
        return next((client_id for client_id, c in list(live.items()) if c is connection), None)

    def _run_urgent(self) -> None:
        while (job := self._jobs.get()) is not None:
            action, connection = job
            try:
                action(self._client_id(connection))
            except Exception:  # noqa: BLE001 -- the next Stop must run too
                log.exception("an urgent action failed")


_WIRES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def attach(server, wire: Wire) -> None:
    """Remember ``wire`` as ``server``'s (app.origin.OriginGuard.serve)."""
    wire._server = weakref.ref(server)
    _WIRES[server] = wire
    weakref.finalize(server, wire.close)


def wire_of(server) -> Wire | None:
    """The wire in front of ``server``'s websockets, or None (a server started without OriginGuard.serve)."""
    return _WIRES.get(server)
