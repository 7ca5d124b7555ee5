"""app.network and the app's start-up (app.server.start): the names a wildcard bind answers to, the printed URLs
(IPv6 literals in brackets) that work against a real server, a port already taken, and the operator token from a
file or the environment.

The tests whose comment says NEEDS ALLOW_HOSTS construct ``OriginGuard(..., allow_hosts=...)`` (directly or
through app.server.start) and hold only once app.origin takes that keyword: for a wildcard bind, ``names()`` is the
loopback names plus ``allow_hosts`` (lower case, an IPv6 literal in brackets) instead of None (any Host)."""

from __future__ import annotations

import base64
import os
import socket
import urllib.parse
from pathlib import Path

import pytest
import viser

from app import network
from app.browser import free_port
from app.operators import Operators
from app.origin import OriginGuard
from app.server import PORT_TAKEN, Args, start, url_lines

FAST = {"prior": "heuristic", "segmenter": "geometric"}  # no network weights to load before the refusal


def _handshake(address: str, port: int, host: str, origin: str | None, path: str = "/") -> int:
    """The HTTP status a websocket handshake with these headers, sent to ``address``:``port``, gets."""
    key = base64.b64encode(os.urandom(16)).decode()
    lines = [f"GET {path} HTTP/1.1", f"Host: {host}", "Upgrade: websocket", "Connection: Upgrade",
             f"Sec-WebSocket-Key: {key}", "Sec-WebSocket-Version: 13",
             f"Sec-WebSocket-Protocol: viser-v{viser.__version__}"]  # fmt: skip
    if origin is not None:
        lines.append(f"Origin: {origin}")
    with socket.create_connection((address, port), timeout=10) as s:
        s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        return int(s.recv(4096).split(b" ", 2)[1])


def _open_operator_url(url: str) -> int:
    """What a browser that opened the printed operator ``url`` gets for its websocket: the handshake viser's page
    makes (to the ``websocket`` address the URL carries, with the page's origin)."""
    page = urllib.parse.urlsplit(url)
    websocket = urllib.parse.urlsplit(urllib.parse.parse_qs(page.query)["websocket"][0])
    assert websocket.netloc == page.netloc
    return _handshake(websocket.hostname, websocket.port, websocket.netloc, f"http://{page.netloc}",
                      f"/?{websocket.query}")  # fmt: skip


# ------------------------------------------------------------------------------------------------ names
def test_url_hosts_bracket_ipv6_literals_only():
    assert [network.url_host(h) for h in ("::1", "[::1]", "fd00::2", "127.0.0.1", "robot-7.lab")] == [
        "[::1]", "[::1]", "[fd00::2]", "127.0.0.1", "robot-7.lab"]  # fmt: skip
    assert network.url_hosts("::1", ()) == ("[::1]",)
    assert network.url_hosts("0.0.0.0", ("robot-7.lab", "fd00::2")) == ("robot-7.lab", "[fd00::2]")
    assert network.url_hosts("::", ()) == ("[::1]",)  # no name found: the loopback of the bound family
    assert network.url_hosts("0.0.0.0", ()) == ("127.0.0.1",)


def test_allow_host_names_are_checked_and_need_a_wildcard_bind():
    assert network.allowed_hosts("0.0.0.0", ("Robot-7.LAB", "[FD00::2]", "robot-7.lab")) == ("robot-7.lab", "fd00::2")
    for bad in ("http://robot-7.lab", "robot-7.lab:8080", "", "a b", "0.0.0.0", "::", "robot/x"):
        with pytest.raises(ValueError, match="--allow-host"):
            network.allowed_hosts("0.0.0.0", (bad,))
    with pytest.raises(ValueError, match="needs a wildcard --host"):
        network.allowed_hosts("127.0.0.1", ("robot-7.lab",))
    assert network.allowed_hosts("127.0.0.1", ()) == ()


def test_without_allow_host_a_wildcard_bind_answers_to_this_machine_s_names(monkeypatch, caplog):
    """This machine's host name and its addresses of the bound family (loopback and link-local ones left out), said
    in the log; a machine whose names cannot be looked up gives none, without an error."""

    def getaddrinfo(host, port, family=0, *args):
        assert host == "robot-7"
        found = [(socket.AF_INET, "10.1.2.3"), (socket.AF_INET, "127.0.1.1"), (socket.AF_INET6, "fd00::7"),
                 (socket.AF_INET6, "fe80::1%eth0")]  # fmt: skip
        return [(f, socket.SOCK_STREAM, 6, "", (a, 0)) for f, a in found if family in (0, f)]

    with monkeypatch.context() as patch:
        patch.setattr(socket, "gethostname", lambda: "robot-7")
        patch.setattr(socket, "getaddrinfo", getaddrinfo)
        patch.setattr(network, "_PROBES", {})  # no default-route probe: the names come from the lookup alone
        patch.setattr(network, "_proc_inet6", lambda: ["fd00::8"])
        ipv4 = network.allowed_hosts("0.0.0.0")
        ipv6 = network.allowed_hosts("::")
    assert ipv4 == ("10.1.2.3", "robot-7")
    assert ipv6 == ("fd00::7", "fd00::8", "robot-7")
    assert "--allow-host" in caplog.text and "10.1.2.3, robot-7" in caplog.text

    def broken(*args):
        raise socket.gaierror("no name resolution here")

    with monkeypatch.context() as patch:
        patch.setattr(socket, "gethostname", broken)
        patch.setattr(socket, "getaddrinfo", broken)
        patch.setattr(network, "_PROBES", {})
        assert network.allowed_hosts("0.0.0.0") == ()


def test_a_wildcard_bind_refuses_a_host_it_was_not_named_by():  # NEEDS ALLOW_HOSTS
    """DNS rebinding on a wildcard bind: a page under a name the server was not given is refused (today any Host
    passes); its given names, in any case, and the loopback ones pass."""
    for bind in ("0.0.0.0", "::"):
        guard = OriginGuard(bind, allow_hosts=("robot-7.lab", "fd00::2"))
        assert guard.check("robot-7.lab:8080", "http://robot-7.lab:8080") is None
        assert guard.check("Robot-7.LAB:8080", None) is None
        assert guard.check("[fd00::2]:8080", "http://[fd00::2]:8080") is None
        assert guard.check("localhost:8080", "http://localhost:8080") is None
        assert guard.check("[::1]:8080", "http://[::1]:8080") is None
        assert "Host" in guard.check("evil.example:8080", "http://evil.example:8080")
        assert "Host" in guard.check("10.9.9.9:8080", None)


# ------------------------------------------------------------------------------------------------ IPv6
def test_a_server_bound_to_one_ipv6_address_answers_to_it_in_brackets():  # NEEDS app.origin's IPv6 fix
    """--host fd00::2: a browser's Host is [fd00::2]:PORT (a URL's IPv6 host is bracketed); today names() holds the
    bare fd00::2 and the handshake is refused."""
    guard = OriginGuard("fd00::2")
    assert guard.check("[fd00::2]:8080", "http://[fd00::2]:8080") is None
    assert guard.check("[FD00::2]:8080", None) is None
    assert "Host" in guard.check("evil.example:8080", None)


@pytest.mark.parametrize("bind", ["::1", "::"])  # "::" NEEDS ALLOW_HOSTS
def test_an_ipv6_server_s_printed_urls_open_its_websocket(bind):
    """--host ::1 and --host ::: the operator URL the app prints (IPv6 in brackets) opens the websocket of a real
    server, with the token; so does each watch URL's host, and a foreign Host is refused. (The old print was
    http://::1:PORT, no URL at all, and for :: http://127.0.0.1:PORT, where a server bound to :: does not listen.)"""
    allowed = network.allowed_hosts(bind)
    # as app.server.start builds it (whose allow_hosts is () for a bind to one address)
    guard = OriginGuard(bind, allow_hosts=allowed) if network.is_wildcard(bind) else OriginGuard(bind)
    server = guard.serve(free_port(), verbose=False)
    try:
        port = server.get_port()
        operators = Operators(server, "s3cret-token", lambda text: None)
        hosts = network.url_hosts(bind, allowed)
        lines = url_lines(operators, hosts)
        operate = next(line.split(": ", 1)[1] for line in lines.splitlines() if "operate:" in line)
        assert operate.startswith(f"http://{hosts[0]}:{port}/")
        assert _open_operator_url(operate) == 101
        for host in hosts:
            assert f"http://{host}:{port}" in lines
            address = host.strip("[]")
            if ":" in address:  # an IPv6 address of this machine's: a browser elsewhere reaches it there
                assert _handshake(address, port, f"{host}:{port}", f"http://{host}:{port}") == 101
        assert _handshake("::1", port, f"[::1]:{port}", f"http://[::1]:{port}") == 101
        assert _handshake("::1", port, f"evil.example:{port}", f"http://evil.example:{port}") == 403
    finally:
        server.stop()


# ------------------------------------------------------------------------------------------------ start-up
def test_a_port_taken_is_refused_not_moved(tmp_path, capsys):  # NEEDS ALLOW_HOSTS
    """viser takes the next free port when the one asked for is taken: the app stops that server and exits 2
    saying so, instead of printing a URL that another program answers."""
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        assert start(Args(port=port, runs_dir=tmp_path, **FAST)) == 2
        assert capsys.readouterr().err.strip() == PORT_TAKEN.format(port=port)
        assert PORT_TAKEN.format(port=port) == (f"port {port} is taken (by another program or another Ajar); "
                                                "choose another with --port")  # fmt: skip
    with socket.socket() as probe:  # the server viser started on the next port is gone
        assert probe.connect_ex(("127.0.0.1", port + 1)) != 0


def test_the_operator_token_comes_from_the_flag_a_file_or_the_environment(tmp_path):
    """--token, then --token-file, then $AJAR_TOKEN, then None (a random one): the token need not be on the
    command line, where ps shows it."""
    path = tmp_path / "token"
    path.write_text("  file-token-123\n")
    env = {"AJAR_TOKEN": "env-token-456"}
    assert network.operator_token("flag-token-789", path, env) == "flag-token-789"
    assert network.operator_token(None, path, env) == "file-token-123"
    assert network.operator_token(None, None, env) == "env-token-456"
    assert network.operator_token(None, None, {}) is None
    assert network.operator_token(None, None, {"AJAR_TOKEN": " "}) is None  # set but empty: as unset


def test_a_bad_token_file_or_variable_is_a_clear_error(tmp_path, capsys, monkeypatch):
    """A missing or unreadable file, one that is not a regular file (a FIFO would block: not opened), or a token
    that is not one: an error naming the source and what a token must be; the app exits 2 before it listens."""
    short = tmp_path / "short"
    short.write_text("abc\n")
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    big = tmp_path / "big"
    big.write_text("x" * 10_000)
    cases = {tmp_path / "absent": "cannot read it", short: "the token must be at least 8 characters",
             fifo: "not a regular file", big: "over the 4096", tmp_path: "not a regular file"}  # fmt: skip
    for path, reason in cases.items():
        with pytest.raises(ValueError, match=reason) as refused:
            network.operator_token(None, path, {})
        assert str(refused.value).startswith(f"--token-file {path}: ")
    with pytest.raises(ValueError, match=r"^\$AJAR_TOKEN: the token must be at least 8"):
        network.operator_token(None, None, {"AJAR_TOKEN": "no spaces allowed"})
    with pytest.raises(ValueError, match="^--token: "):
        network.operator_token("short", None, {})
    monkeypatch.setenv("AJAR_TOKEN", "bad token")
    assert start(Args(port=free_port(), runs_dir=tmp_path, **FAST)) == 2
    assert "$AJAR_TOKEN: the token must be" in capsys.readouterr().err
    assert start(Args(port=free_port(), runs_dir=tmp_path, token_file=Path(tmp_path / "absent"), **FAST)) == 2
    assert f"--token-file {tmp_path / 'absent'}: cannot read it" in capsys.readouterr().err
