"""app.origin: only the app's own pages, under a name the server answers to, open its websocket. The handshakes go
to a real server (raw HTTP, so the Host header can lie as a DNS-rebinding page's does), and a real Chromium opens a
foreign page that tries, so an upgrade of viser or websockets that bypasses the guard fails here."""

import base64
import os
import shutil
import socket
from pathlib import Path

import pytest
import viser

from app.browser import CHROMIUM, free_port, wait_until
from app.origin import OriginGuard


def test_the_rules():
    local = OriginGuard("127.0.0.1")
    assert local.check("127.0.0.1:8080", None) is None  # a program (viser's Python client, the benches)
    assert local.check("127.0.0.1:8080", "http://127.0.0.1:8080") is None  # the app's own page
    assert local.check("localhost:8080", "http://localhost:8080") is None
    assert local.check("[::1]:8080", "http://[::1]:8080") is None
    assert "Origin" in local.check("127.0.0.1:8080", "https://evil.example")
    assert "Origin" in local.check("127.0.0.1:8080", "http://127.0.0.1:9999")  # another local server's page
    assert "Origin" in local.check("127.0.0.1:8080", "null")  # a sandboxed frame or a file:// page
    assert "Host" in local.check("evil.example:8080", "http://evil.example:8080")  # DNS rebinding
    assert local.check(None, None) == "no Host header"
    everywhere = OriginGuard("0.0.0.0", allow_hosts=("robot-7.lab",))
    assert everywhere.check("robot-7.lab:8080", "http://robot-7.lab:8080") is None  # reached by its own name
    assert "Origin" in everywhere.check("robot-7.lab:8080", "http://evil.example")
    assert "Host" in everywhere.check("evil.example:8080", "http://evil.example:8080")  # rebinding, bound everywhere
    assert OriginGuard("fd00::2").check("[fd00::2]:8080", "http://[fd00::2]:8080") is None  # an IPv6 bind
    proxied = OriginGuard("127.0.0.1", allow=("https://ajar.example.org",))
    assert proxied.check("127.0.0.1:8080", "https://ajar.example.org") is None
    for bad in ("ajar.example.org", "https://ajar.example.org/app", "ftp://x"):
        with pytest.raises(ValueError, match="not an origin"):
            OriginGuard("127.0.0.1", allow=(bad,))


def _handshake(port: int, host: str, origin: str | None) -> int:
    """The HTTP status a websocket handshake with these headers gets."""
    key = base64.b64encode(os.urandom(16)).decode()
    lines = ["GET / HTTP/1.1", f"Host: {host}", "Upgrade: websocket", "Connection: Upgrade",
             f"Sec-WebSocket-Key: {key}", "Sec-WebSocket-Version: 13",
             f"Sec-WebSocket-Protocol: viser-v{viser.__version__}"]  # fmt: skip
    if origin is not None:
        lines.append(f"Origin: {origin}")
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        return int(s.recv(4096).split(b" ", 2)[1])


@pytest.fixture()
def guarded():
    guard = OriginGuard("127.0.0.1")
    server = guard.serve(free_port(), verbose=False)
    try:
        yield guard, server, server.get_port()
    finally:
        server.stop()


def test_a_real_server_refuses_foreign_handshakes_and_serves_its_own(guarded):
    guard, server, port = guarded
    assert _handshake(port, f"127.0.0.1:{port}", f"http://127.0.0.1:{port}") == 101
    assert _handshake(port, f"127.0.0.1:{port}", None) == 101
    assert guard.refused == 0
    assert _handshake(port, f"127.0.0.1:{port}", "https://evil.example") == 403
    assert _handshake(port, f"evil.example:{port}", f"http://evil.example:{port}") == 403
    assert guard.refused == 2 and "Host" in guard.last_refusal
    # the page itself is still served (plain HTTP is not a websocket handshake)
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
        assert s.recv(64).startswith(b"HTTP/1.1 200")


def test_the_guard_leaves_other_servers_alone(guarded):
    import websockets.asyncio.server as ws_server

    assert ws_server.serve.__module__.startswith("websockets")  # serve() is patched only while viser starts


@pytest.mark.slow
def test_a_foreign_page_in_chromium_cannot_open_the_websocket(guarded, tmp_path):
    if not Path(CHROMIUM).exists() or shutil.which("chromium") is None:
        pytest.fail("Debian's chromium is missing: bash scripts/setup.sh installs it (or deselect: -m 'not browser')")
    from playwright.sync_api import sync_playwright

    from app.browser import foreign_page_result, launch_chromium

    guard, server, port = guarded
    with sync_playwright() as pw:
        browser = launch_chromium(pw)
        assert foreign_page_result(browser, port) == "refused"
        own = browser.new_page()  # the app's own page still connects
        own.goto(f"http://127.0.0.1:{port}/")
        wait_until(lambda: len(server.get_clients()) == 1, 30, "the app's own page to connect")
        browser.close()
    assert guard.refused >= 1 and "Origin" in guard.last_refusal
