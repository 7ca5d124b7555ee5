"""app.gate: what a page sends through viser's websocket reaches the app only as a typed value of a known control.
The crafted updates of the safety issue go through a real server and a real websocket, so an upgrade of viser that
lets them through again fails here."""

import asyncio
import time

import msgspec
import pytest
import viser
import websockets

from app.browser import free_port
from app.gate import GuiGate
from app.origin import OriginGuard
from app.panels import SEED_MAX, Panels

CAMERA = {"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (1.0, 1.0, 1.0), "fov": 1.0,
          "near": 0.01, "far": 100.0, "image_height": 480, "image_width": 640, "look_at": (0.0, 0.0, 0.0),
          "up_direction": (0.0, 0.0, 1.0)}  # fmt: skip
"""What a page sends first: viser counts a client connected from its first camera message."""


@pytest.fixture()
def served():
    server = OriginGuard("127.0.0.1").serve(free_port(), verbose=False)
    gate = GuiGate(server)
    panels = Panels(server)
    panels.register(gate)
    pressed = []
    panels.stop.on_click(lambda event: pressed.append("stop"))
    try:
        yield server, gate, panels, pressed
    finally:
        server.stop()


def _send(port: int, messages: list[dict]) -> None:
    """Connect as a page would (viser counts a client connected at its first camera message), send ``messages``
    (msgpack, as viser's client does), then hang up."""

    async def run() -> None:
        url = f"ws://127.0.0.1:{port}"
        async with websockets.connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None) as ws:
            for message in [CAMERA, *messages]:
                await ws.send(msgspec.msgpack.encode(message))
            await asyncio.sleep(0.3)

    asyncio.run(run())


def _update(handle, **updates) -> dict:
    return {"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": updates}


def _wait(condition, seconds: float = 5.0) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.02)
    return condition()


def test_every_control_the_panel_shows_has_a_rule(served):
    server, gate, _, _ = served
    assert gate.registered() == set(server.gui._gui_input_handle_from_uuid)


def test_crafted_updates_are_dropped_and_the_controls_keep_working(served):
    server, gate, panels, pressed = served
    crafted = [
        _update(panels.stop, update_cb=[]),  # would remove Stop's callback for everyone
        _update(panels.stop, removed=True),  # would kill the control
        _update(panels.hold, value=True, removed=True),  # a value with another attribute riding along
        _update(panels.seed, value=-1),
        _update(panels.seed, value=2**63 - 1),
        _update(panels.seed, value=2.5),
        _update(panels.seed, value=float("nan")),
        _update(panels.seed, value="7"),
        _update(panels.hold, value=1),  # not a bool
        _update(panels.scene, value="x" * 4000),
        _update(panels.scene, value="no such scene"),
        _update(panels.episode_pick, value="../../etc/passwd"),
        _update(panels.stop, value=False),
        {"type": "GuiUpdateMessage", "uuid": "not-a-control", "updates": {"value": True}},
        {
            "type": "FileTransferStartUpload",
            "source_component_uuid": panels.seed._impl.uuid,
            "transfer_uuid": "t",
            "filename": "x",
            "mime_type": "text/plain",
            "part_count": 0,
            "size_bytes": 0,
        },  # fmt: skip
        {"type": "ShareUrlRequest"},
    ]
    _send(server.get_port(), crafted)
    assert _wait(lambda: gate.rejected == len(crafted)), (gate.rejected, gate.last_rejection)
    assert panels.seed.value == 0 and panels.hold.value is False and panels.scene.value == next(iter(panels.options))
    stop_state = panels.stop._impl
    assert not stop_state.removed and len(stop_state.update_cb) == 1
    # the page's own updates still pass: a seed in range, a checkbox, a button press
    scene = list(panels.options)[3]
    _send(server.get_port(), [_update(panels.seed, value=SEED_MAX), _update(panels.hold, value=True),
                              _update(panels.scene, value=scene), _update(panels.stop, value=True)])  # fmt: skip
    assert _wait(lambda: pressed == ["stop"] and panels.seed.value == SEED_MAX), (
        pressed,
        panels.seed.value,
        gate.last_rejection,
    )
    assert panels.hold.value is True and panels.scene.value == scene
    assert gate.rejected == len(crafted)


@pytest.mark.slow
def test_only_the_token_operates_and_anyone_may_stop(tmp_path):
    """The operator is the page whose websocket carries the token; a page without it watches, cannot Take control,
    and its Stop still reaches the session; when the operator leaves, no one operates."""
    from app.server import OperatorApp
    from sim.cell import CellConfig

    server = OriginGuard("127.0.0.1").serve(free_port(), verbose=False)
    app = OperatorApp(server, CellConfig(runs_dir=tmp_path, real_time=False), token="s3cret-token")
    stops = []
    real_stop = app.cell.stop
    app.cell.stop = lambda: stops.append(1) or real_stop()
    port = server.get_port()
    assert "token%3Ds3cret-token" in app.operators.url()

    async def run() -> None:
        proto = [f"viser-v{viser.__version__}"]
        async with websockets.connect(f"ws://127.0.0.1:{port}/?token=wrong-token", subprotocols=proto) as watcher:
            await watcher.send(msgspec.msgpack.encode(CAMERA))
            await asyncio.sleep(0.5)
            assert app.operators.operator is None  # a wrong token watches
            async with websockets.connect(f"ws://127.0.0.1:{port}/?token=s3cret-token", subprotocols=proto) as op:
                await op.send(msgspec.msgpack.encode(CAMERA))
                await asyncio.sleep(0.5)
                operator = app.operators.operator
                assert operator is not None
                await watcher.send(msgspec.msgpack.encode(_update(app.panels.take, value=True)))
                await watcher.send(msgspec.msgpack.encode(_update(app.panels.stop, value=True)))
                await watcher.send(msgspec.msgpack.encode(_update(app.panels.seed, value=7)))
                await watcher.send(msgspec.msgpack.encode(_update(app.panels.hold, value=True)))
                await asyncio.sleep(0.5)
                assert app.operators.operator == operator  # Take control without the token: refused
                assert stops == [1]  # the watcher's Stop reached the session
                assert app.panels.seed.value == 0 and app.panels.hold.value is False  # a watcher changes nothing
                assert "only the operator" in app.gate.last_rejection
                await op.send(msgspec.msgpack.encode(_update(app.panels.seed, value=7)))
                await asyncio.sleep(0.5)
                assert app.panels.seed.value == 7  # the operator's own change passes
            await asyncio.sleep(0.5)
            assert app.operators.operator is None  # the operator left: no one operates, control is not handed on

    try:
        asyncio.run(run())
    finally:
        app.shutdown()
        server.stop()
    with pytest.raises(ValueError, match="at least 8 characters"):
        OperatorApp.__init__(object.__new__(OperatorApp), server, CellConfig(), token="short")


@pytest.mark.slow
def test_a_part_held_open_is_closed_once_the_operator_has_been_gone_a_while(tmp_path):
    from dataclasses import replace

    from app.server import OperatorApp
    from pipeline.control.controller import ControllerConfig, TrialState
    from sim.cell import CellConfig, SceneChoice

    server = OriginGuard("127.0.0.1").serve(free_port(), verbose=False)
    config = CellConfig(scene=SceneChoice("cabinet", 0, 2), runs_dir=tmp_path, real_time=False)
    app = OperatorApp(server, config, token="s3cret-token", hold_grace=1.0)
    port = server.get_port()

    async def run() -> None:
        proto = [f"viser-v{viser.__version__}"]
        async with websockets.connect(f"ws://127.0.0.1:{port}/?token=s3cret-token", subprotocols=proto) as op:
            await op.send(msgspec.msgpack.encode(CAMERA))
            await asyncio.sleep(0.5)
            assert app.operators.operator is not None
            assert app.cell.wait_idle(60)
            app.cell.click_handle(2, replace(ControllerConfig(), hold_open=True)).result(timeout=60)
            deadline = time.monotonic() + 120
            while app.cell.state != "hold" and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            assert app.cell.state == "hold"
            await asyncio.sleep(2.0)
            assert app.cell.state == "hold"  # the operator is there: the hold waits for Close
        left = time.monotonic()
        while app.cell.busy and time.monotonic() - left < 120:
            await asyncio.sleep(0.05)

    try:
        asyncio.run(run())
        summary = app.cell.last_outcome
        assert summary is not None and summary.result.state is TrialState.SUCCEEDED, summary
        assert app.cell.world.part_joint_positions()[2] < 0.05, "the drawer was closed"
    finally:
        app.shutdown()
        server.stop()


def test_a_click_in_the_3d_view_passes_only_with_a_finite_ray(served):
    server, gate, _, _ = served
    clicks = []
    server.scene.on_click()(lambda event: clicks.append(event.ray_direction))
    nan = float("nan")

    def pointer(origin, direction, screen=((0.5, 0.5),)):
        return {"type": "ScenePointerMessage", "event_type": "click", "ray_origin": origin, "ray_direction": direction,
                "screen_pos": screen, "modifier": None}  # fmt: skip

    bad = [pointer(None, (0.0, 0.0, 1.0)), pointer((0.0, 0.0, 0.0), None), pointer((nan, 0.0, 0.0), (0.0, 0.0, 1.0)),
           pointer((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), pointer((0.0, 0.0, 0.0), (0.0, float("inf"), 1.0)),
           pointer((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), screen=())]  # fmt: skip
    _send(server.get_port(), [*bad, pointer((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))])
    assert _wait(lambda: gate.rejected == len(bad) and clicks), (gate.rejected, gate.last_rejection, clicks)
    assert clicks == [(0.0, 0.0, 1.0)]  # the well-formed click reached the app


@pytest.mark.slow
def test_the_pusher_survives_an_exception_and_keeps_streaming(tmp_path, caplog, monkeypatch):
    """An exception in the pusher's hold watch (it once ended the thread, and the stream and the hold watch with
    it, for good) is logged, and the camera frames keep going out."""
    import time

    from app import server as server_module
    from app.server import OperatorApp
    from sim.cell import CellConfig

    server = OriginGuard("127.0.0.1").serve(free_port(), verbose=False)
    app = OperatorApp(server, CellConfig(runs_dir=tmp_path, real_time=False), token="s3cret-token")
    try:
        assert app.cell.wait_idle(120)
        failures = []

        def broken(_app) -> None:
            failures.append(1)
            raise RuntimeError("a broken hold watch")

        monkeypatch.setattr(server_module, "_end_abandoned_hold", broken)
        deadline = time.monotonic() + 10
        while len(failures) < 3 and time.monotonic() < deadline:
            time.sleep(0.1)
        frames = app.frames_pushed
        time.sleep(2.0)
        assert len(failures) >= 3 and app._pusher.is_alive()
        assert app.frames_pushed > frames  # still streaming
        assert "checking the part held open failed" in caplog.text
    finally:
        app.shutdown()
        server.stop()
