"""Who operates the app: the browser whose websocket was opened with the operator token (the operator URL the app
prints at start carries it); every other browser watches. One operator at a time: a browser with the token that
connects, or presses Take control, becomes it and the previous one is told; when the operator leaves, no one operates
until a browser with the token comes. Commands from one browser are debounced (a flood of presses is one command).
"""

from __future__ import annotations

import asyncio
import math
import secrets
import threading
import time
import urllib.parse
from collections.abc import Callable

MAX_CLIENTS = 16
"""Browsers connected at once; the next is told so and closed."""
DEBOUNCE = 0.3
"""[s] a browser's repeat of the same command within this is dropped (Stop excepted)."""


def check_token(token: str) -> str:
    """``token`` if usable as the operator token, else ValueError saying what one must be."""
    if len(token) < 8 or not token.isascii() or not token.replace("-", "").replace("_", "").isalnum():
        raise ValueError("--token: at least 8 characters of letters, digits, '-' and '_'")
    return token


class Operators:
    """The operator and the watchers of ``server`` (a viser server). ``token``: the operator token (default: a
    random one); ``show_role(text)`` is told who operates whenever that changes (the panel's role line)."""

    def __init__(self, server, token: str | None, show_role: Callable[[str], None]) -> None:
        self.server = server
        self.token = check_token(token) if token is not None else secrets.token_urlsafe(16)
        self.operator: int | None = None
        """The operator's client id, or None: no one operates."""
        self.gone_since = time.monotonic()
        """Wall time [s] the last operator left (no operator yet: the start)."""
        self._show_role = show_role
        self._last_command: dict[tuple[int, str], float] = {}  # (client, command) -> when it was last given
        self._lock = threading.Lock()

    def url(self, host: str = "127.0.0.1") -> str:
        """The page address that makes a browser the operator: viser's page told to open its websocket with the
        token (the page's own query string does not reach the server; the websocket's does)."""
        port = self.server.get_port()
        websocket = f"ws://{host}:{port}/?token={self.token}"
        return f"http://{host}:{port}/?websocket={urllib.parse.quote(websocket, safe='')}"

    def has_token(self, client) -> bool:
        """Whether ``client``'s websocket was opened with the operator token."""
        connection = self._connection(client)
        if connection is None or connection.request is None:
            return False
        query = urllib.parse.parse_qs(urllib.parse.urlsplit(connection.request.path).query)
        given = query.get("token", [""])[0]
        return secrets.compare_digest(given.encode(), self.token.encode())

    def admit(self, client) -> bool:
        """A browser connected: False (and it is told and closed) past MAX_CLIENTS; else it operates if it has the
        token, or is told it watches."""
        if len(self.server.get_clients()) > MAX_CLIENTS:
            client.add_notification("Ajar", f"Too many browsers ({MAX_CLIENTS} at most): this one is closed.",
                                    color="red")  # fmt: skip
            connection = self._connection(client)
            loop = getattr(self.server._websock_server, "_background_event_loop", None)
            if connection is not None and loop is not None:  # closed on viser's event loop
                asyncio.run_coroutine_threadsafe(connection.close(), loop)
            return False
        if self.has_token(client):
            self.grant(client)
        else:
            client.add_notification("Ajar", "You are watching: open the operator URL to operate.",
                                    auto_close_seconds=5.0)  # fmt: skip
        self.show()
        return True

    def grant(self, client) -> None:
        """Make ``client`` the operator; the previous one is told."""
        previous, self.operator = self.operator, client.client_id
        if previous is not None and previous != client.client_id:
            other = self.server.get_clients().get(previous)
            if other is not None:
                other.add_notification("Control taken", f"Client {client.client_id} is the operator now; you are "
                                       "watching.", auto_close_seconds=8.0, color="yellow")  # fmt: skip
        client.add_notification("Ajar", "You are the operator.", auto_close_seconds=4.0)
        self.show()

    def leave(self, client) -> None:
        """A browser disconnected: if it operated, no one does until a browser with the token comes."""
        if self.operator == client.client_id:
            self.operator = None
            self.gone_since = time.monotonic()
        self.show()

    def gone_for(self, seconds: float) -> bool:
        """No one has operated for at least ``seconds`` (a part held open waits that long for its operator)."""
        return self.operator is None and time.monotonic() - self.gone_since >= seconds

    def allows(self, client) -> bool:
        """True for the operator's browser (and for calls from the app itself, ``client`` None); a watcher is told
        why its command was refused."""
        if client is None or client.client_id == self.operator:
            return True
        client.add_notification("Watching", "Only the operator acts here: open the operator URL to operate.",
                                auto_close_seconds=4.0, color="yellow")  # fmt: skip
        return False

    def debounced(self, client, command: str) -> bool:
        """False (and the command is dropped) when ``client`` gave the same command less than DEBOUNCE seconds ago:
        a flood of presses or clicks is one command. Stop is never debounced."""
        if client is None:
            return True
        now, key = time.monotonic(), (client.client_id, command)
        with self._lock:
            if now - self._last_command.get(key, -math.inf) < DEBOUNCE:
                return False
            if len(self._last_command) > 4 * MAX_CLIENTS:
                self._last_command.clear()
            self._last_command[key] = now
        return True

    def show(self) -> None:
        """Tell the panel who operates and how many watch."""
        watchers = max(0, len(self.server.get_clients()) - (self.operator is not None))
        operator = "none" if self.operator is None else f"client {self.operator}"
        self._show_role(f"operator: {operator}, {watchers} watching")

    def _connection(self, client):
        """``client``'s websocket connection (viser keeps it privately), or None once it is gone."""
        return self.server._websock_server._live_connections.get(client.client_id)
