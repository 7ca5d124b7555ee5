"""app.wire: the bounds on what each websocket may put on the server, tried on a real server with pages that speak
viser's protocol (msgpack over a websocket, the first message a camera report)."""

import asyncio
import socket
import threading
import time

import msgspec
import pytest
import viser
import websockets

from app.browser import free_port
from app.origin import SECURITY_HEADERS, OriginGuard
from app.wire import WireConfig, wire_of

CAMERA = {"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (1.0, 1.0, 1.0), "fov": 1.0,
          "near": 0.01, "far": 100.0, "image_height": 480, "image_width": 640, "look_at": (0.0, 0.0, 0.0),
          "up_direction": (0.0, 0.0, 1.0)}  # fmt: skip
TOKEN = "wire-test-token"


def camera(x: float) -> bytes:
    return msgspec.msgpack.encode({**CAMERA, "position": (x, 1.0, 1.0)})


def _wait(condition, seconds: float = 5.0) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


@pytest.fixture()
def served():
    def start(**config):
        guard = OriginGuard("127.0.0.1", wire=WireConfig(**config))
        server = guard.serve(free_port(), verbose=False)
        wire = wire_of(server)
        wire.set_token(TOKEN)
        started.append(server)
        return server, wire

    started = []
    try:
        yield start
    finally:
        for server in started:
            server.stop()


async def _open(port: int, token: str | None = None, first_camera: bool = True):
    url = f"ws://127.0.0.1:{port}/" + (f"?token={token}" if token else "")
    ws = await websockets.connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None, open_timeout=20)
    if first_camera:
        await ws.send(camera(1.0))
    return ws


def _drain_task(ws):
    async def drain():
        try:
            async for _ in ws:
                pass
        except websockets.ConnectionClosed:
            pass

    return asyncio.ensure_future(drain())


def test_a_message_over_the_cap_closes_only_its_connection(served):
    server, wire = served()
    port = server.get_port()

    async def run():
        good, bad = await _open(port), await _open(port)
        tasks = [_drain_task(good)]
        await asyncio.sleep(0.3)
        await bad.send(b"\x00" * (8 * 1024 * 1024))
        with pytest.raises(websockets.ConnectionClosed) as closed:
            while True:  # what the server had sent, then the close
                await asyncio.wait_for(bad.recv(), 10)
        await good.send(camera(2.0))  # the other page goes on
        await asyncio.sleep(0.3)
        assert good.state is websockets.protocol.State.OPEN
        for task in tasks:
            task.cancel()
        await good.close()
        return closed.value

    closed = asyncio.run(run())
    assert closed.rcvd is not None and closed.rcvd.code == 1009  # message too big


def test_connections_are_capped_at_the_handshake_with_a_slot_for_the_token(served):
    server, wire = served(max_connections=4, token_slots=1)
    port = server.get_port()

    async def run():
        watchers = [await _open(port) for _ in range(3)]
        with pytest.raises(websockets.InvalidStatus) as refused:
            await _open(port)
        operator = await _open(port, TOKEN)  # the kept slot
        with pytest.raises(websockets.InvalidStatus):
            await _open(port, TOKEN)
        for ws in [*watchers, operator]:
            await ws.close()
        return refused.value.response.status_code

    assert asyncio.run(run()) == 503
    assert wire.refused == 2
    assert _wait(lambda: wire.connections == 0)


def test_a_socket_that_never_reports_its_camera_is_closed(served):
    server, wire = served(first_camera_s=0.5)
    port = server.get_port()

    async def run():
        silent = await _open(port, first_camera=False)
        talking = await _open(port)
        task = _drain_task(talking)
        with pytest.raises(websockets.ConnectionClosed):
            while True:
                await asyncio.wait_for(silent.recv(), 5)
        await asyncio.sleep(0.6)
        state = talking.state
        task.cancel()
        await talking.close()
        return state

    assert asyncio.run(run()) is websockets.protocol.State.OPEN
    assert wire.closed_silent == 1


def test_camera_reports_are_coalesced_and_the_latest_arrives(served):
    server, wire = served(camera_hz=20.0, watcher_rate=1e4, watcher_burst=10_000)
    port = server.get_port()
    reports = []
    server.on_client_connect(lambda client: client.camera.on_update(lambda cam: reports.append(cam.position[0])))

    async def run():
        ws = await _open(port)
        task = _drain_task(ws)
        started = time.monotonic()
        for k in range(2000):
            await ws.send(camera(2.0 + k))
        await asyncio.sleep(0.5)
        elapsed = time.monotonic() - started
        task.cancel()
        await ws.close()
        return elapsed

    elapsed = asyncio.run(run())
    assert _wait(lambda: reports and reports[-1] == 2.0 + 1999), reports[-5:]
    assert len(reports) <= 20.0 * elapsed + 3, (len(reports), elapsed)


def test_a_watchers_flood_is_read_at_its_rate_and_malformed_messages_dropped(served):
    server, wire = served(watcher_rate=20.0, watcher_burst=20)
    port = server.get_port()
    seen = []
    interface = server.gui._websock_interface
    interface.register_handler(
        viser._messages.GuiUpdateMessage, lambda c, m: seen.append((time.monotonic(), m.updates))
    )

    def update(who: str, k: int) -> bytes:
        return msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": "x", "updates": {who: k}})

    async def run():
        watcher, operator = await _open(port), await _open(port, TOKEN)
        tasks = [_drain_task(watcher), _drain_task(operator)]
        for payload in (b"\xc1 not msgpack", msgspec.msgpack.encode([1, 2]), "a text frame"):
            await watcher.send(payload)
        started = time.monotonic()
        for k in range(100):
            await watcher.send(update("watcher", k))
        for k in range(100):
            await operator.send(update("operator", k))
        await asyncio.sleep(1.0)
        states = watcher.state, operator.state
        for task in tasks:
            task.cancel()
        await watcher.close()
        await operator.close()
        return started, states

    started, states = asyncio.run(run())
    assert states == (websockets.protocol.State.OPEN,) * 2  # a bad message closes nothing
    now = list(seen)  # the server may still be reading the watcher's backlog
    watcher = [t - started for t, u in now if "watcher" in u]
    operator = [t - started for t, u in now if "operator" in u]
    assert len(operator) == 100 and max(operator) < 0.5  # the operator's page is read at once
    # the watcher's: its burst (less the three bad frames), then 20 a second; the rest waited
    in_a_second = sum(t < 1.0 for t in watcher)
    assert 20 + 20 * 0.7 <= in_a_second <= 20 + 20 * 1.2, (in_a_second, watcher[-3:])
    assert [u["watcher"] for _, u in now if "watcher" in u] == list(range(len(watcher)))  # in order, none skipped
    assert wire.dropped == 3 and wire.throttles >= 1


def test_stop_runs_at_once_while_the_thread_pool_is_backed_up(served):
    """Three watchers' camera reports, each callback slow, queue seconds of work on viser's shared pool; a press
    of the Stop control from a fourth page runs within a tenth of a second (it waited behind them before)."""
    server, wire = served(camera_hz=1e6)  # no coalescing: every report queues its callback
    port = server.get_port()
    button = server.gui.add_button("Stop")
    pressed_at = []
    wire.urgent(button._impl.uuid, lambda client_id: pressed_at.append(time.monotonic()))
    slow = threading.Semaphore(0)
    server.on_client_connect(lambda client: client.camera.on_update(lambda cam: slow.acquire(timeout=0.2)))
    press = msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": button._impl.uuid, "updates": {"value": True}})

    async def run():
        floods = [await _open(port) for _ in range(3)]
        page = await _open(port)
        tasks = [_drain_task(ws) for ws in [*floods, page]]
        for k in range(300):
            for ws in floods:
                await ws.send(camera(2.0 + k))
        await asyncio.sleep(0.3)
        queued = server._thread_executor._work_queue.qsize()
        sent = time.monotonic()
        await page.send(press)
        await asyncio.sleep(0.5)
        for task in tasks:
            task.cancel()
        for ws in [*floods, page]:
            await ws.close()
        return sent, queued

    sent, queued = asyncio.run(run())
    assert queued > 300  # camera callbacks queued on the pool: over two seconds of its work
    assert len(pressed_at) == 1 and pressed_at[0] - sent < 0.1, [t - sent for t in pressed_at]


def test_every_page_carries_the_security_headers(served):
    server, _ = served()
    with socket.create_connection(("127.0.0.1", server.get_port()), timeout=10) as s:
        s.sendall(f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{server.get_port()}\r\n\r\n".encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += s.recv(4096)
    lines = head.split(b"\r\n\r\n")[0].decode().lower()
    for name, value in SECURITY_HEADERS.items():
        assert f"{name.lower()}: {value.lower()}" in lines, lines
