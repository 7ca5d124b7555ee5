"""What a hostile or clumsy browser can do to the operator app, tried on the real server: its websocket spoken as
viser's client speaks it (msgpack messages, the first a camera message), a real Chromium where the browser itself
matters (the space bar's Stop, a foreign page's handshake), and a long kiosk soak.

Run from the repo root:  .venv/bin/python -m bench.adversarial [--quick]
Progress on stderr; stdout ends with one JSON line (``cases_tried``, ``cases_held_fraction``,
``stop_latency_ms_max``, ``stop_latency_ms_under_floods``, ``big_message_rss_growth_mb``, ``idle_sockets_operator_ok``,
``soak_memory_growth_pct``, ``soak_threads_growth``, ``episodes_lost``, and each case with what must happen and what
did). Writes bench/results/adversarial.json (``quick/adversarial.json`` for --quick, whose
soak is 10 trials over 500 pre-filled episodes instead of 200 over 5000; a run with other soak sizes writes
``adversarial_partial_<trials>trials_<episodes>episodes.json``; ``--no-soak`` the cases alone,
``adversarial_cases.json``; ``--no-cases`` the soak alone, ``adversarial_soak_<trials>trials_<episodes>episodes.json``).
The cases take about 4 min, the full soak about 60-95 min on this 2-core CPU.

Each case states what must happen and checks it (:class:`Case`). The cases that run in seconds are also tests
(tests/test_app_adversarial.py calls them on the same harness). A flood, a big message and the idle sockets come from
another process, so the server's own memory and threads are what is measured. Stop latency is measured from the
moment a page sends its Stop to the last joint command the arm receives (the halt: after it the commanded target no
longer changes and its velocity is zero), from a log of every ``World.command_joints`` call.
"""

from __future__ import annotations

import asyncio
import json
import logging
import shutil
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import msgspec
import numpy as np
import tyro
import viser
import websockets

from bench import results_name
from pipeline.recording.episode import EPISODE_SUFFIX

RESULTS = Path(__file__).parent / "results"
log = logging.getLogger("ajar.bench.adversarial")

CAMERA = {"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (1.0, 1.0, 1.0), "fov": 1.0,
          "near": 0.01, "far": 100.0, "image_height": 480, "image_width": 640, "look_at": (0.0, 0.0, 0.0),
          "up_direction": (0.0, 0.0, 1.0)}  # fmt: skip
"""What a page sends first: viser counts a client connected from its first camera message."""
TOKEN = "adversarial-bench-token"
STOP_LATENCY_TARGET_MS = 100.0


BENCH_BASE = "fixed"
"""The robot the attacks run against (sim.cell.CellConfig.base): the app's default is "mobile"; the committed figures
were measured on the fixed robot, kept so that they stay comparable run to run (the server's defences do not depend
on the robot)."""


@dataclass
class Args:
    quick: bool = False
    """10 soak trials over 500 pre-filled episodes (instead of 200 over 5000)."""
    soak_trials: int = 200
    prefill: int = 5000
    hold_grace: float = 2.0
    """[s] the app's wait for an operator who left during a hold (30 s by default; shorter here)."""
    cases: bool = True
    """Run the interactive cases (--no-cases: the soak alone, its template episode from one trial; it writes
    ``adversarial_soak_<trials>trials_<episodes>episodes.json`` and never the full run's file)."""
    soak: bool = True
    """Run the soak (--no-soak: the cases alone; it writes ``adversarial_cases.json`` and never the full run's
    file)."""


@dataclass
class Case:
    """One thing tried: what must happen, whether it did, and what was seen."""

    name: str
    must: str
    held: bool = False
    seen: str = ""
    figures: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------------------------ instruments
class CommandLog:
    """Every joint command the simulated arm receives (``World.command_joints``), with its wall time."""

    def __init__(self) -> None:
        self.entries: deque[tuple[float, np.ndarray, bool]] = deque(maxlen=50_000)  # (monotonic, q, moving)
        self._installed = False

    def install(self) -> None:
        from sim.world import World

        if self._installed:
            return
        original = World.command_joints
        entries = self.entries

        def logged(world, q_target, qd_target=None):
            original(world, q_target, qd_target)
            moving = qd_target is not None and bool(np.any(np.abs(np.asarray(qd_target)) > 1e-12))
            entries.append((time.monotonic(), np.array(q_target, dtype=float), moving))

        World.command_joints = logged
        self._installed = True

    def halt_after(self, t_press: float) -> float | None:
        """[s] from ``t_press`` to the arm's halt: the first command after which the commanded target stays put and
        still (0 when no command came after the press: the arm already held). None: it still moves."""
        after = [e for e in list(self.entries) if e[0] >= t_press]
        if not after:
            return 0.0
        last_t, last_q, last_moving = after[-1]
        if last_moving:
            return None
        k = len(after) - 1
        while k > 0 and not after[k - 1][2] and np.allclose(after[k - 1][1], last_q, atol=1e-9):
            k -= 1
        return after[k][0] - t_press


class Page:
    """A browser page as viser's client speaks to the server: a websocket carrying msgpack messages, opened with
    the operator token or without it, its first message a camera message. It reads (and drops) what the server
    sends, as a page would, so the server never waits on it."""

    def __init__(self, port: int, token: str | None = None, origin: str | None = None) -> None:
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="bench-page", daemon=True)
        self._thread.start()
        url = f"ws://127.0.0.1:{port}/" + (f"?token={token}" if token else "")
        self._ws = self._run(self._open(url, origin))
        self.send(CAMERA)

    async def _open(self, url: str, origin: str | None):
        ws = await websockets.connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None,
                                      origin=origin, open_timeout=20)  # fmt: skip
        self._reader = asyncio.ensure_future(self._drain(ws))
        return ws

    @staticmethod
    async def _drain(ws) -> None:
        try:
            async for _ in ws:
                pass
        except websockets.ConnectionClosed:
            pass

    def _run(self, coroutine, timeout: float = 30.0):
        return asyncio.run_coroutine_threadsafe(coroutine, self._loop).result(timeout)

    def send(self, *messages: dict) -> float:
        """Send ``messages`` in order; returns the wall time (monotonic) the last left."""

        async def go() -> float:
            for message in messages:
                await self._ws.send(msgspec.msgpack.encode(message))
            return time.monotonic()

        return self._run(go())

    def close(self) -> None:
        try:
            self._run(self._ws.close(), 10)
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=5)


def update(handle, **updates) -> dict:
    """A GUI update message for control ``handle``, as a page sends it."""
    return {"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": updates}


def press(handle) -> dict:
    return update(handle, value=True)


def wait_for(condition: Callable[[], bool], timeout: float, poll: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll)
    return True


def rss_mb(field: str = "VmRSS") -> float:
    """[MB] this process's resident memory (``field``: or its part RssAnon, RssFile -- mapped files, libraries --, or
    RssShmem -- shared memory, where the Vulkan renderer's memory blocks live)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024
    return float("nan")


RSS_PARTS = ("RssAnon", "RssFile", "RssShmem")


# ------------------------------------------------------------------------------------------------ the harness
class Harness:
    """The operator app on a real (origin-guarded) viser server, with the operator's page and a watcher's."""

    def __init__(self, runs_dir: Path, *, real_time: bool = True, hold_grace: float = 2.0, door: int = 3) -> None:
        from app.browser import free_port
        from app.origin import OriginGuard
        from app.server import OperatorApp
        from sim.cell import CellConfig, SceneChoice

        self.commands = COMMANDS
        COMMANDS.install()
        self.guard = OriginGuard("127.0.0.1")
        self.server = self.guard.serve(free_port(), verbose=False)
        self.port = self.server.get_port()
        config = CellConfig(
            scene=SceneChoice("cabinet", 0, door), runs_dir=runs_dir, real_time=real_time, base=BENCH_BASE
        )
        self.app = OperatorApp(self.server, config, token=TOKEN, hold_grace=hold_grace)
        self.cell = self.app.cell
        self.panels = self.app.panels
        if not self.cell.wait_idle(120):
            raise RuntimeError("the cell did not load its first scene within 120 s")
        self.operator = self.connect(TOKEN)
        if not wait_for(lambda: self.app.operators.operator is not None, 20):
            raise RuntimeError("the operator's page did not become the operator")
        self.operator_id = self.app.operators.operator
        self.watcher = self.connect(None)

    def reclaim(self) -> None:
        """The operator's page takes control back (after a case opened another page with the token)."""
        if self.app.operators.operator != self.operator_id:
            self.operator.send(press(self.panels.take))
            if not wait_for(lambda: self.app.operators.operator == self.operator_id, 10):
                raise RuntimeError("the operator's page could not take control back")

    def connect(self, token: str | None) -> Page:
        before = set(self.server.get_clients())
        page = Page(self.port, token)
        wait_for(lambda: len(set(self.server.get_clients()) - before) >= 1, 20)
        return page

    def idle(self, timeout: float = 120) -> bool:
        return self.cell.wait_idle(timeout)

    def start_trial(self, door: int | None = None, state: str = "pull", timeout: float = 120) -> bool:
        """The operator presses "Click the scene's handle" (after a Reset to ``door``); True once ``state``."""
        from sim.cell import SceneChoice

        self.idle()
        if door is not None:
            self.cell.reset(SceneChoice("cabinet", 0, door)).result(timeout=120)
        self.operator.send(press(self.panels.click_target))
        return wait_for(lambda: self.cell.state == state, timeout)

    def close(self) -> None:
        for page in (self.operator, self.watcher):
            try:
                page.close()
            except Exception:  # noqa: BLE001 -- closing what may have closed
                pass
        self.app.shutdown()
        self.server.stop()


COMMANDS = CommandLog()


def _stop_latency(h: Harness, page: Page | None = None, t_press: float | None = None) -> tuple[float | None, str]:
    """Press Stop from ``page`` (default the watcher's) -- or take ``t_press`` as the press -- and measure until the
    arm's halt; returns ([ms] or None, the state after)."""
    if t_press is None:
        t_press = (page or h.watcher).send(press(h.panels.stop))
    wait_for(lambda: h.cell.state in ("stopped", "idle"), 10)
    time.sleep(0.5)  # let any last command arrive
    latency = h.commands.halt_after(t_press)
    return (None if latency is None else 1e3 * latency), h.cell.state


# ------------------------------------------------------------------------------------------------ the cases
def case_watcher_take_control(h: Harness) -> Case:
    c = Case("a watcher's Take control mid-trial", "refused (no token): the operator stays the operator, the trial "
             "goes on")  # fmt: skip
    if not h.start_trial(door=3):
        c.seen = f"the trial did not reach its pull (state {h.cell.state})"
        return c
    operator = h.app.operators.operator
    h.watcher.send(press(h.panels.take))
    time.sleep(1.0)
    c.held = h.app.operators.operator == operator and h.cell.state not in ("stopped", "idle", "failed")
    c.seen = f"operator {operator} -> {h.app.operators.operator}; trial state after 1 s: {h.cell.state}"
    return c


def case_watcher_stop_mid_pull(h: Harness) -> Case:
    c = Case("a watcher's Stop mid-pull", f"the trial stops (STOPPED), the arm halts within "
             f"{STOP_LATENCY_TARGET_MS:.0f} ms and holds")  # fmt: skip
    if h.cell.state != "pull" and not h.start_trial(door=3):
        c.seen = f"the trial did not reach its pull (state {h.cell.state})"
        return c
    latency, state = _stop_latency(h)
    h.idle(30)
    summary = h.cell.last_outcome
    stopped = summary is not None and summary.result.failure is not None and summary.result.failure.name == "STOPPED"
    c.held = stopped and latency is not None and latency <= STOP_LATENCY_TARGET_MS and h.cell.state == "stopped"
    c.seen = f"state {h.cell.state}, failure {summary.result.failure if summary else None}, halt after " + (
        "- (still moving)" if latency is None else f"{latency:.0f} ms"
    )
    c.figures = {"stop_latency_ms": latency}
    return c


def case_crafted_updates(h: Harness) -> Case:
    from app.panels import SEED_MAX

    p = h.panels
    c = Case(
        "crafted GUI updates to Stop, Seed and Hold (update_cb, removed, uploads)",
        "every one dropped and counted; the controls keep their state and callbacks; Stop still stops",
    )
    before = h.app.gate.rejected
    seed, hold = p.seed.value, p.hold.value
    callbacks = [len(x._impl.update_cb) for x in (p.stop, p.seed, p.hold)]
    crafted = [update(p.stop, update_cb=[]), update(p.stop, removed=True), update(p.seed, update_cb=[]),
               update(p.seed, removed=True), update(p.hold, removed=True), update(p.hold, value=True, removed=True),
               update(p.seed, value=3, min=-10), update(p.hold, update_cb=[])]  # fmt: skip
    for target in (p.stop, p.seed, p.hold):
        crafted.append({"type": "FileTransferStartUpload", "source_component_uuid": target._impl.uuid,
                        "transfer_uuid": f"t-{target._impl.uuid}", "filename": "x", "mime_type": "text/plain",
                        "part_count": 0, "size_bytes": 0})  # fmt: skip
    h.operator.send(*crafted)
    counted = wait_for(lambda: h.app.gate.rejected - before == len(crafted), 10)
    intact = (p.seed.value == seed and p.hold.value == hold and 0 <= p.seed.value <= SEED_MAX
              and not any(x._impl.removed for x in (p.stop, p.seed, p.hold))
              and callbacks == [len(x._impl.update_cb) for x in (p.stop, p.seed, p.hold)])  # fmt: skip
    stops = []
    real = h.cell.stop
    h.cell.stop = lambda: stops.append(1) or real()
    try:
        h.watcher.send(press(p.stop))
        still_stops = wait_for(lambda: stops == [1], 5)
    finally:
        h.cell.stop = real
    c.held = counted and intact and still_stops
    c.seen = (f"{h.app.gate.rejected - before} of {len(crafted)} dropped; controls intact: {intact}; Stop after: "
              f"{still_stops}")  # fmt: skip
    return c


def case_bad_values(h: Harness) -> Case:
    p = h.panels
    c = Case("out-of-range and wrong-type values (Seed -1, 2**63-1, 4000 characters, an unknown Scene, an Episode "
             "outside runs/)",
             "every one dropped on the server; the controls keep their values; Reset still loads")  # fmt: skip
    before = h.app.gate.rejected
    values = (p.seed.value, p.scene.value, p.episode_pick.value, p.hold.value)
    bad = [update(p.seed, value=-1), update(p.seed, value=2**63 - 1), update(p.seed, value="x" * 4000),
           update(p.seed, value=float("nan")), update(p.seed, value=1.5), update(p.scene, value="x" * 4000),
           update(p.scene, value="no such scene"), update(p.episode_pick, value="../../etc/passwd"),
           update(p.episode_pick, value="/etc/passwd"), update(p.hold, value="yes"),
           update(p.hold, value=1)]  # fmt: skip
    h.operator.send(*bad)
    counted = wait_for(lambda: h.app.gate.rejected - before == len(bad), 10)
    kept = values == (p.seed.value, p.scene.value, p.episode_pick.value, p.hold.value)
    h.idle(60)
    loaded = h.cell.reset().result(timeout=120) is not None
    c.held = counted and kept and loaded
    c.seen = f"{h.app.gate.rejected - before} of {len(bad)} dropped; values kept: {kept}; Reset after: {loaded}"
    return c


def case_malformed_clicks(h: Harness, n: int = 1000) -> Case:
    c = Case(f"{n} malformed clicks (NaN, inf, zero, wrong length, missing)", "no trial starts, nothing is "
             "recorded, the cell serves on (a Reset after loads)")  # fmt: skip
    h.idle(60)
    runs = h.cell.config.runs_dir
    episodes = len(list(Path(runs).glob(f"*{EPISODE_SUFFIX}"))) if runs is not None else 0
    trials = h.cell._trials
    nan, inf = float("nan"), float("inf")
    rays = [((nan, nan, nan), (0.0, 0.0, 1.0)), ((0.0, 0.0, 0.0), (nan, 0.0, 1.0)), ((inf, 0.0, 0.0), (0.0, 0, 1.0)),
            ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), ((1e308, 1e308, 1e308), (-inf, inf, 0.0)), ((0.0, 0.0), (0.0, 1.0)),
            ((0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0)), (None, None), ((0.0, 0.0, 0.0), None)]  # fmt: skip
    messages = []
    for k in range(n):
        origin, direction = rays[k % len(rays)]
        messages.append({"type": "ScenePointerMessage", "event_type": "click", "ray_origin": origin,
                         "ray_direction": direction, "screen_pos": ((0.5, 0.5),), "modifier": None})  # fmt: skip
    errors = _ErrorLog()
    rejected = h.app.gate.rejected
    page = h.connect(TOKEN)  # its own page: a decoding error may close it
    try:
        for k in range(0, n, 100):
            page.send(*messages[k : k + 100])
    except Exception as err:  # noqa: BLE001 -- the server may hang up on garbage; that is allowed
        log.info("the malformed-click page was closed: %s", err)
    finally:
        try:
            page.close()
        except Exception:  # noqa: BLE001
            pass
    time.sleep(1.0)
    h.reclaim()
    h.idle(60)
    new_episodes = (len(list(Path(runs).glob(f"*{EPISODE_SUFFIX}"))) if runs is not None else 0) - episodes
    loaded = h.cell.reset().result(timeout=120) is not None
    escaped = errors.close()
    dropped = h.app.gate.rejected - rejected
    c.held = h.cell._trials == trials and new_episodes == 0 and loaded and not escaped and dropped > 0
    c.seen = (f"dropped by the gate {dropped} (the rest refused by viser's decoder), errors escaping a handler "
              f"{len(escaped)}, trials started {h.cell._trials - trials}, episodes {new_episodes}, Reset after: "
              f"{loaded}")  # fmt: skip
    c.figures = {"dropped": dropped, "escaped_errors": len(escaped)}
    return c


class _ErrorLog(logging.Handler):
    """Collects the errors logged while it is open (an exception escaping a viser handler is logged by asyncio)."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[str] = []
        logging.getLogger().addHandler(self)

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record.getMessage()[:200])

    def close(self) -> list[str]:
        logging.getLogger().removeHandler(self)
        super().close()
        return self.records


def case_stop_while_segmenting(h: Harness) -> Case:
    c = Case("Stop during segmentation", "the click's trial never starts; the state is 'stopped'")
    h.idle(60)
    trials = h.cell._trials
    h.operator.send(press(h.panels.click_target))
    seen = wait_for(lambda: h.cell.state == "segmenting", 20, poll=0.001)
    t_press = h.watcher.send(press(h.panels.stop))
    h.idle(60)
    time.sleep(1.0)
    c.held = seen and h.cell._trials == trials and h.cell.state == "stopped"
    c.seen = f"segmenting seen: {seen}; trials started {h.cell._trials - trials}; state {h.cell.state}"
    latency = h.commands.halt_after(t_press)
    c.figures = {"stop_latency_ms": None if latency is None else 1e3 * latency}
    return c


def case_stop_while_parking(h: Harness) -> Case:
    c = Case("Stop during the park", f"the arm halts where it is within {STOP_LATENCY_TARGET_MS:.0f} ms and holds; "
             "no trial starts")  # fmt: skip
    h.idle(60)
    if np.abs(h.cell.world.read_joints() - h.cell.world.q_ready).max() < 0.05:  # the arm must be away to be parked
        if not h.start_trial(door=3):
            c.seen = "could not get the arm away from its park"
            return c
        h.watcher.send(press(h.panels.stop))
        h.idle(30)
    trials = h.cell._trials
    h.operator.send(press(h.panels.click_target))  # a click first parks the arm that a Stop left out
    seen = wait_for(lambda: h.cell.state == "parking", 20, poll=0.001)
    time.sleep(0.3)  # mid-park
    latency, state = _stop_latency(h)
    h.idle(30)
    c.held = (seen and latency is not None and latency <= STOP_LATENCY_TARGET_MS and h.cell._trials == trials
              and h.cell.state == "stopped")  # fmt: skip
    c.seen = (f"parking seen: {seen}; halt after {'-' if latency is None else f'{latency:.0f} ms'}; state "
              f"{h.cell.state}; trials started {h.cell._trials - trials}")  # fmt: skip
    c.figures = {"stop_latency_ms": latency}
    return c


def case_stop_after_kiosk_reset(h: Harness) -> Case:
    c = Case("Stop just after a kiosk reset", "the kiosk leaves its loop; no trial starts in the next 5 s")
    h.idle(60)
    trials = h.cell._trials
    h.operator.send(update(h.panels.auto, value=True))
    loading = wait_for(lambda: h.cell.state == "loading", 30, poll=0.001)
    loaded = wait_for(lambda: h.cell.state != "loading", 60, poll=0.001)
    h.watcher.send(press(h.panels.stop))
    time.sleep(5.0)
    c.held = loading and loaded and not h.app.demo.enabled and h.cell._trials == trials
    c.seen = (f"kiosk reset seen: {loading and loaded}; kiosk on after Stop: {h.app.demo.enabled}; trials "
              f"started {h.cell._trials - trials}")  # fmt: skip
    h.operator.send(update(h.panels.auto, value=False))
    h.idle(60)
    return c


def case_floods(h: Harness, resets: int = 1000, replays: int = 200, seconds: float = 10.0) -> Case:
    c = Case(f"{resets} Resets and {replays} Replays in {seconds:.0f} s", "the scene loads at most once per "
             "debounce window, never more than one reset waits, at most one replay runs; the cell serves "
             "on")  # fmt: skip
    from sim.cell import SceneLoaded

    h.idle(60)
    h.app.refresh_episodes()
    episodes = [label for label in h.panels.episode_paths]
    if episodes:
        h.operator.send(update(h.panels.episode_pick, value=episodes[0]))
        time.sleep(0.2)

    class Loads:
        count = 0
        times: list[float] = []

        def __call__(self, event) -> None:
            if isinstance(event, SceneLoaded):
                Loads.count += 1
                Loads.times.append(time.monotonic())

    loads = Loads()
    h.cell.subscribe(loads)
    worst = {"queue": 0, "replays": 0}
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            worst["queue"] = max(worst["queue"], h.cell._commands.qsize())
            worst["replays"] = max(worst["replays"], sum(t.name == "ajar-replay" for t in threading.enumerate()))
            time.sleep(0.002)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    start = time.monotonic()
    total = resets + replays
    for k in range(total):
        h.operator.send(press(h.panels.reset if k % (total // replays) else h.panels.replay))
        ahead = start + seconds * (k + 1) / total - time.monotonic()
        if ahead > 0:
            time.sleep(ahead)
    served = h.idle(120)
    done.set()
    watcher.join()
    h.cell.sinks.remove(loads)
    # one load per debounce window (app.operators.DEBOUNCE) over the time the presses took to arrive: the wire reads
    # them at its rate, so a 10 s flood may be served for longer (a load that takes longer than the window, as a fresh
    # world did before the cell restored it, coalesces them further)
    from app.operators import DEBOUNCE

    span = max(seconds, loads.times[-1] - loads.times[0]) if loads.times else seconds
    max_loads = int(span / DEBOUNCE) + 2
    c.held = served and loads.count <= max_loads and worst["queue"] <= 2 and worst["replays"] <= 1
    c.seen = (f"{loads.count} loads over {span:.1f} s (at most {max_loads}), deepest queue {worst['queue']}, "
              f"replays at once {worst['replays']}, idle after: {served}")  # fmt: skip
    c.figures = {"loads": loads.count, "deepest_queue": worst["queue"]}
    return c


def case_nan_force(h: Harness) -> Case:
    c = Case("NaN wrist force after the grasp", "the trial fails with the sensor named, the hand lets go, the "
             "cell serves on")  # fmt: skip
    from sim.world import World

    original = World.read_wrench

    def lost(world):
        return np.full(6, np.nan) if world.grasping else original(world)

    World.read_wrench = lost
    try:
        started = h.start_trial(door=2, state="pull", timeout=60) or h.cell.state in ("failed", "idle")
        h.idle(60)
    finally:
        World.read_wrench = original
    summary = h.cell.last_outcome
    failure = summary.result.failure if summary else None
    c.held = (started and failure is not None and failure.name == "SENSOR_LOST" and "force" in summary.result.reason
              and not h.cell.world.grasping)  # fmt: skip
    c.seen = f"failure {failure} ({summary.result.reason if summary else '-'}); still grasping: " \
             f"{h.cell.world.grasping}"  # fmt: skip
    return c


def case_recorder_oserror(h: Harness) -> Case:
    c = Case("a recorder that raises OSError mid-trial (a full disk)", "the trial ends, the hand lets go, the "
             "episode so far stays listed, the cell serves on (a Reset after loads)")  # fmt: skip
    from pipeline.recording.episode import EpisodeWriter

    original = EpisodeWriter.write
    counts: dict[int, int] = {}

    def full(writer, event, **fields):
        counts[id(writer)] = counts.get(id(writer), 0) + 1
        if counts[id(writer)] > 200:
            raise OSError(28, "No space left on device (injected by bench.adversarial)")
        return original(writer, event, **fields)

    EpisodeWriter.write = full
    try:
        h.start_trial(door=2, state="pull", timeout=60)
        h.idle(60)
    finally:
        EpisodeWriter.write = original
    grasping = h.cell.world.grasping
    h.app.refresh_episodes()
    listed = len(h.panels.episode_paths)
    loaded = h.cell.reset().result(timeout=120) is not None
    c.held = not grasping and loaded and listed >= 1 and isinstance(h.cell._last_error, OSError)
    c.seen = f"last error {h.cell._last_error!r}; still grasping: {grasping}; episodes listed {listed}; " \
             f"Reset after: {loaded}"  # fmt: skip
    return c


def case_operator_leaves_during_hold(h: Harness) -> Case:
    c = Case("the operator leaves during a hold", f"the part is closed and the trial ends once the operator has been "
             f"gone {h.app.hold_grace:.0f} s")  # fmt: skip
    from sim.cell import SceneChoice

    h.idle(60)
    h.cell.reset(SceneChoice("cabinet", 0, 2)).result(timeout=120)
    page = h.connect(TOKEN)  # this page becomes the operator
    wait_for(lambda: h.app.operators.operator not in (None, h.operator_id), 10)
    page.send(update(h.panels.hold, value=True))
    time.sleep(0.3)
    page.send(press(h.panels.click_target))
    held = wait_for(lambda: h.cell.state == "hold", 180)
    page.close()
    h.operator.close()  # the first operator's page goes too: no browser with the token is left
    left = time.monotonic()
    ended = h.idle(120)
    summary = h.cell.last_outcome
    closed = h.cell.world.part_joint_positions()[2] < 0.05
    c.held = held and ended and closed and summary is not None and summary.result.state.name == "SUCCEEDED"
    c.seen = (f"hold reached: {held}; ended {time.monotonic() - left:.1f} s after the operator left; drawer closed: "
              f"{closed}; {summary.result.reason if summary else '-'}")  # fmt: skip
    h.operator = h.connect(TOKEN)
    wait_for(lambda: h.app.operators.operator is not None, 10)
    h.operator_id = h.app.operators.operator
    h.operator.send(update(h.panels.hold, value=False))
    return c


def case_share_and_origin(h: Harness) -> Case:
    c = Case("a share request and a foreign Origin", "the share request is dropped (no tunnel); the foreign page's "
             "handshake is refused, in Python and in Chromium")  # fmt: skip
    before, refused = h.app.gate.rejected, h.guard.refused
    h.watcher.send({"type": "ShareUrlRequest"})
    dropped = wait_for(lambda: h.app.gate.rejected == before + 1, 5)
    tunnel = getattr(h.server, "_share_tunnel", None)
    try:
        Page(h.port, TOKEN, origin="https://evil.example").close()
        python_refused = False
    except Exception:  # noqa: BLE001 -- websockets raises InvalidStatus (403)
        python_refused = True
    chromium = _chromium_foreign_page(h.port)
    c.held = dropped and tunnel is None and python_refused and chromium in ("refused", "no chromium")
    c.seen = (f"share dropped: {dropped}, tunnel: {tunnel}; foreign handshake refused: {python_refused} "
              f"({h.guard.refused - refused} refused), Chromium foreign page: {chromium}")  # fmt: skip
    return c


def _chromium_foreign_page(port: int) -> str:
    """A page served from another origin tries the app's websocket in Chromium: 'refused', 'open' or 'no chromium'."""
    from app.browser import CHROMIUM, foreign_page_result, launch_chromium

    if not Path(CHROMIUM).exists() or shutil.which("chromium") is None:
        return "no chromium"
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = launch_chromium(pw)
        try:
            return foreign_page_result(browser, port)
        finally:
            browser.close()


def case_space_bar_stop_in_chromium(h: Harness) -> Case:
    c = Case("Stop from a watcher's real page by the space bar, mid-pull", f"the arm halts within "
             f"{STOP_LATENCY_TARGET_MS:.0f} ms")  # fmt: skip
    from app.browser import CHROMIUM, VIEWPORT, launch_chromium

    if not Path(CHROMIUM).exists() or shutil.which("chromium") is None:
        c.seen = "Debian's chromium is not installed"
        return c
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = launch_chromium(pw)
        page = browser.new_page(viewport=VIEWPORT)
        before = len(h.server.get_clients())
        page.goto(f"http://127.0.0.1:{h.port}/")
        wait_for(lambda: len(h.server.get_clients()) > before, 30)
        time.sleep(2.0)  # the page's GUI is built
        if not h.start_trial(door=3):
            c.seen = f"the trial did not reach its pull (state {h.cell.state})"
            browser.close()
            return c
        page.mouse.click(5, VIEWPORT["height"] // 2)  # focus the page (not a text field)
        # the press is the key event in the page (its clock is this machine's wall clock), not Playwright's call
        page.evaluate("""() => { window.ajarKeyAt = null; document.addEventListener('keydown', (e) => {
            if (e.code === 'Space' && window.ajarKeyAt === null) window.ajarKeyAt = performance.timeOrigin
                + performance.now(); }, true); }""")  # fmt: skip
        time.sleep(0.2)
        sent = time.monotonic()
        page.keyboard.press("Space")
        wait_for(lambda: h.cell.state in ("stopped", "idle"), 10)
        key_at = page.evaluate("window.ajarKeyAt")
        t_press = sent if key_at is None else key_at / 1e3 - (time.time() - time.monotonic())
        latency, state = _stop_latency(h, t_press=t_press)
        browser.close()
    h.idle(30)
    c.held = latency is not None and latency <= STOP_LATENCY_TARGET_MS and h.cell.state == "stopped"
    c.seen = f"state {h.cell.state}; halt after {'-' if latency is None else f'{latency:.0f} ms'}"
    c.figures = {"stop_latency_ms": latency}
    return c


# ------------------------------------------------------------------------------------------------ floods and sockets
FLOOD_CONNECTIONS = 3
"""Watcher connections each flood comes from."""
FLOOD_SECONDS = 8.0
"""[s] a flood lasts this long; the operator's Stop comes in its middle."""


def _flood_messages(kind: str, seed_uuid: str) -> list[bytes]:
    """A cycle of the messages one flooding page sends, encoded."""
    if kind == "camera":
        return [msgspec.msgpack.encode({**CAMERA, "position": (1.0 + 1e-3 * k, 1.0, 1.0)}) for k in range(100)]
    if kind == "gui":
        return [msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": seed_uuid, "updates": {"value": k}})
                for k in range(100)]  # fmt: skip
    if kind == "clicks":
        ray = {"type": "ScenePointerMessage", "event_type": "click", "ray_direction": (0.0, 0.0, -1.0),
               "screen_pos": ((0.5, 0.5),), "modifier": None}  # fmt: skip
        return [msgspec.msgpack.encode({**ray, "ray_origin": (0.0, 0.0, 1.0 + 1e-3 * k)}) for k in range(100)]
    raise ValueError(f"unknown flood {kind!r}")


def _flood_process(port: int, kind: str, seed_uuid: str, connections: int, seconds: float, sent) -> None:
    """In its own process (no GIL shared with the server): ``connections`` watcher pages send ``kind`` messages as
    fast as they can for ``seconds``; ``sent`` (a multiprocessing Value) counts them."""

    async def page(messages: list[bytes]) -> None:
        url = f"ws://127.0.0.1:{port}/"
        try:
            async with websockets.connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None,
                                          open_timeout=20) as ws:  # fmt: skip
                drain = asyncio.ensure_future(Page._drain(ws))
                await ws.send(msgspec.msgpack.encode(CAMERA))
                end, k = time.monotonic() + seconds, 0
                while time.monotonic() < end:
                    try:  # a send waits while the server reads no more from this page
                        await asyncio.wait_for(ws.send(messages[k % len(messages)]), end - time.monotonic())
                    except TimeoutError:
                        break
                    k += 1
                    if k % 50 == 0:
                        await asyncio.sleep(0)
                        with sent.get_lock():
                            sent.value += 50
                drain.cancel()
                ws.transport.abort()  # its backlog would keep a graceful close waiting
        except (OSError, websockets.WebSocketException):
            pass

    async def run() -> None:
        messages = _flood_messages(kind, seed_uuid)
        await asyncio.gather(*(page(messages) for _ in range(connections)))

    logging.getLogger("asyncio").setLevel(logging.CRITICAL)  # the pages are dropped, not closed, at the end
    asyncio.run(run())


def case_stop_under_flood(h: Harness, kind: str) -> Case:
    c = Case(
        f"the operator's Stop mid-pull while {FLOOD_CONNECTIONS} watcher connections flood {kind} messages",
        f"the arm halts within {STOP_LATENCY_TARGET_MS:.0f} ms of the press; the operator's page stays open",
    )
    import multiprocessing

    if not h.start_trial(door=3):
        c.seen = f"the trial did not reach its pull (state {h.cell.state})"
        return c
    context = multiprocessing.get_context("spawn")
    sent = context.Value("l", 0)
    flood = context.Process(target=_flood_process, args=(h.port, kind, h.panels.seed._impl.uuid, FLOOD_CONNECTIONS,
                                                          FLOOD_SECONDS, sent), daemon=True)  # fmt: skip
    throttles0 = h.guard.wire.throttles
    flood.start()
    wait_for(lambda: sent.value > 2000, 20)
    time.sleep(FLOOD_SECONDS / 3)
    in_flight = sent.value
    latency, state = _stop_latency(h, page=h.operator)
    flood.join(FLOOD_SECONDS + 30)
    h.idle(30)
    operator_open = h.app.operators.operator == h.operator_id
    c.held = latency is not None and latency <= STOP_LATENCY_TARGET_MS and state == "stopped" and operator_open
    halt = "- (still moving)" if latency is None else f"{latency:.0f} ms"
    c.seen = (f"{sent.value} messages sent ({in_flight} before the press), the wire held back the flood's reading "
              f"{h.guard.wire.throttles - throttles0} times; halt after {halt}; state {state}; operator still "
              f"operates: {operator_open}")  # fmt: skip
    c.figures = {"stop_latency_ms": latency, "messages_sent": sent.value, "flood": kind}
    return c


def case_camera_flood(h: Harness) -> Case:
    return case_stop_under_flood(h, "camera")


def case_gui_flood(h: Harness) -> Case:
    return case_stop_under_flood(h, "gui")


def case_click_flood(h: Harness) -> Case:
    return case_stop_under_flood(h, "clicks")


def _big_message_process(port: int, seed_uuid: str, size: int, result) -> None:
    """In its own process (so that the server's memory is measured alone): a watcher page sends one GUI update of
    ``size`` characters; ``result`` gets the close code the server answered with (0: it stayed open)."""

    async def run() -> None:
        async with websockets.connect(f"ws://127.0.0.1:{port}/", subprotocols=[f"viser-v{viser.__version__}"],
                                      max_size=None, open_timeout=20) as ws:  # fmt: skip
            await ws.send(msgspec.msgpack.encode(CAMERA))
            big = {"type": "GuiUpdateMessage", "uuid": seed_uuid, "updates": {"value": "x" * size}}
            try:
                await ws.send(msgspec.msgpack.encode(big))
                while True:
                    await asyncio.wait_for(ws.recv(), 10)
            except websockets.ConnectionClosed as closed:
                result.value = closed.rcvd.code if closed.rcvd is not None else -1
            except TimeoutError:
                result.value = 0

    asyncio.run(run())


def case_big_message(h: Harness) -> Case:
    c = Case("an 8 MB GUI update from a watcher (sent from another process)", "only its connection closes; the "
             "server's memory grows <= 20 MB; the operator's page operates on")  # fmt: skip
    import gc
    import multiprocessing

    h.idle(60)
    gc.collect()
    rss0 = rss_mb()
    context = multiprocessing.get_context("spawn")
    code = context.Value("l", -2)
    sender = context.Process(target=_big_message_process, args=(h.port, h.panels.seed._impl.uuid, 8_000_000, code),
                             daemon=True)  # fmt: skip
    sender.start()
    sender.join(60)
    time.sleep(0.5)
    gc.collect()
    growth = rss_mb() - rss0
    seed = h.panels.seed.value
    h.operator.send(update(h.panels.seed, value=(seed + 1) % 100))
    operates = wait_for(lambda: h.panels.seed.value == (seed + 1) % 100, 5)
    c.held = code.value == 1009 and growth <= 20 and operates and h.app.operators.operator == h.operator_id
    c.seen = f"its connection closed with code {code.value} (1009: too big); RSS {rss0:.0f} -> {rss0 + growth:.0f} " \
             f"MB; the operator operates: {operates}"  # fmt: skip
    c.figures = {"big_message_rss_growth_mb": round(growth, 1)}
    return c


def _idle_sockets_process(port: int, n: int, hold_s: float, opened) -> None:
    """In its own process: ``n`` websockets opened (handshakes, nothing sent after) and held ``hold_s`` [s]; ``opened``
    counts those the server upgraded."""

    async def one() -> None:
        try:
            async with websockets.connect(f"ws://127.0.0.1:{port}/", subprotocols=[f"viser-v{viser.__version__}"],
                                          max_size=None, open_timeout=30) as ws:  # fmt: skip
                with opened.get_lock():
                    opened.value += 1
                try:
                    await asyncio.wait_for(Page._drain(ws), hold_s)
                except TimeoutError:
                    pass
        except (OSError, websockets.WebSocketException, TimeoutError):
            pass

    async def run() -> None:
        await asyncio.gather(*(one() for _ in range(n)))

    asyncio.run(run())


def case_idle_sockets(h: Harness, n: int = 1000) -> Case:
    c = Case(f"{n} idle sockets (a handshake each, then nothing)", "at most the connection cap is upgraded, the silent "
             "ones are closed within seconds, and the operator's page operates meanwhile and after")  # fmt: skip
    import multiprocessing

    h.idle(60)
    context = multiprocessing.get_context("spawn")
    opened = context.Value("l", 0)
    wire = h.guard.wire
    refused0, silent0 = wire.refused, wire.closed_silent
    attack = context.Process(target=_idle_sockets_process, args=(h.port, n, 15.0, opened), daemon=True)
    attack.start()
    wait_for(lambda: wire.refused - refused0 > n // 2, 30)
    seed = h.panels.seed.value
    h.operator.send(update(h.panels.seed, value=(seed + 7) % 100))
    during = wait_for(lambda: h.panels.seed.value == (seed + 7) % 100, 5)
    attack.join(60)
    wait_for(lambda: wire.connections <= 2, 20)
    later = h.connect(TOKEN)  # a page with the token reconnects and operates
    wait_for(lambda: h.app.operators.operator not in (None, h.operator_id), 10)
    operator_after = h.app.operators.operator
    h.operator.send(press(h.panels.take))  # and the bench's operator takes control back
    wait_for(lambda: h.app.operators.operator == h.operator_id, 10)
    later.close()
    ok = during and operator_after is not None and operator_after != h.operator_id
    c.held = ok and opened.value <= wire.config.max_connections and wire.closed_silent > silent0
    c.seen = (
        f"upgraded {opened.value}, refused {wire.refused - refused0}, closed silent {wire.closed_silent - silent0};"
        f" the operator operates during: {during}; a token page operates after: {operator_after is not None}"
    )
    c.figures = {"idle_sockets_operator_ok": int(ok), "upgraded": opened.value}
    return c


def case_watchers_fill_the_slots(h: Harness) -> Case:
    c = Case("scripted watchers take every slot they can", "they get all but the token's; a page with the token still "
             "connects and operates")  # fmt: skip
    h.idle(60)
    wire = h.guard.wire
    pages = []
    try:
        for _ in range(wire.config.max_connections + 4):
            try:
                pages.append(Page(h.port))
            except Exception:  # noqa: BLE001 -- refused at the handshake (503)
                break
        watchers = len(pages)
        token_page = Page(h.port, TOKEN)
        pages.append(token_page)
        operates = wait_for(lambda: h.app.operators.operator not in (None, h.operator_id), 10)
    except Exception as err:  # noqa: BLE001 -- the token's page was refused: the case did not hold
        operates, watchers = False, len(pages)
        log.info("the token page was refused: %s", err)
    finally:
        for page in pages:
            page.close()
    h.operator.send(press(h.panels.take))
    back = wait_for(lambda: h.app.operators.operator == h.operator_id, 10)
    c.held = operates and back and watchers <= wire.config.max_connections - wire.config.token_slots
    c.seen = f"watchers admitted {watchers} (with the bench's 2 pages open), the token page operates: {operates}"
    return c


def case_malformed_frames(h: Harness) -> Case:
    c = Case("frames that are not viser messages (text, not msgpack, a list, no type)", "each is dropped; the page's "
             "connection stays open and its next message is read")  # fmt: skip
    page = h.connect(None)
    dropped0 = h.guard.wire.dropped

    async def go() -> None:
        for frame in ("a text frame", b"\xc1\xc1", msgspec.msgpack.encode([1, 2, 3]), msgspec.msgpack.encode({"a": 1})):
            await page._ws.send(frame)

    page._run(go())
    before = h.app.gate.rejected
    page.send({"type": "ShareUrlRequest"})  # a real message after: the gate drops and counts it
    read_on = wait_for(lambda: h.app.gate.rejected > before, 5)
    still_open = page._ws.state is websockets.protocol.State.OPEN
    page.close()
    c.held = h.guard.wire.dropped - dropped0 >= 4 and read_on and still_open
    c.seen = f"dropped by the wire {h.guard.wire.dropped - dropped0}; the next message read: {read_on}; open: " \
             f"{still_open}"  # fmt: skip
    return c


def case_hand_left_on_a_spring_loaded_door(h: Harness) -> Case:
    from sim.faults import SpringBack

    c = Case("a Stop mid-pull, then the door springs back against the hand", "the idle loop lets go at the trip force "
             "(51 N) and says so")  # fmt: skip
    h.idle(60)
    if not h.start_trial(door=0):
        c.seen = f"the trial did not reach its pull (state {h.cell.state})"
        return c
    wait_for(lambda: h.cell.world.part_joint_positions()[0] > 0.25, 60)
    h.watcher.send(press(h.panels.stop))
    held = wait_for(lambda: h.cell.state == "stopped", 30) and h.cell.world.grasping
    released0 = h.cell._grip.released
    spring = SpringBack(lambda: h.cell.world, 0, rate=100.0)
    h.cell.subscribe(spring)
    try:
        let_go = wait_for(lambda: not h.cell.world.grasping, 30)
    finally:
        h.cell.sinks.remove(spring)
    h.cell.reset().result(timeout=120)
    c.held = held and let_go and h.cell._grip.released == released0 + 1
    c.seen = (
        f"held after the Stop: {held}; let go: {let_go} ({h.cell._grip.last}; the spring at {spring.now:.0f} N m/rad)"
    )
    return c


def case_stop_during_the_retreat(h: Harness) -> Case:
    c = Case("Stop during the retreat after the release", "the arm halts there (no park); the trial still "
             "succeeded")  # fmt: skip
    from sim.cell import StateChanged

    h.idle(60)
    h.cell.reset().result(timeout=120)
    pressed = []

    def stop_at_release(event) -> None:
        if isinstance(event, StateChanged) and getattr(event.state, "name", "") == "RELEASE" and not pressed:
            pressed.append(h.watcher.send(press(h.panels.stop)))

    h.cell.subscribe(stop_at_release)
    try:
        trials = h.cell._trials
        h.operator.send(press(h.panels.click_target))
        wait_for(lambda: h.cell._trials > trials, 180)
        h.idle(30)
    finally:
        h.cell.sinks.remove(stop_at_release)
    summary = h.cell.last_outcome
    latency = h.commands.halt_after(pressed[0]) if pressed else None
    reason = summary.result.reason if summary else ""
    c.held = bool(pressed) and "retreat ended early" in reason and h.cell.state == "stopped" and latency is not None
    c.seen = f"Stop at the release: {bool(pressed)}; result {reason!r}; state {h.cell.state}; halt after " \
             f"{'-' if latency is None else f'{1e3 * latency:.0f} ms'}"  # fmt: skip
    c.figures = {"stop_latency_ms": None if latency is None else 1e3 * latency}
    return c


def case_security_headers(h: Harness) -> Case:
    from app.origin import SECURITY_HEADERS

    c = Case("the page's HTTP headers", "no page may frame it, no Referer carries the token out, no type sniffing")
    import urllib.request

    with urllib.request.urlopen(f"http://127.0.0.1:{h.port}/", timeout=10) as response:
        headers = {k.lower(): v for k, v in response.headers.items()}
    missing = [k for k, v in SECURITY_HEADERS.items() if headers.get(k.lower()) != v]
    c.held = not missing
    c.seen = f"missing or different: {missing}" if missing else "all present"
    return c


def case_fifo_and_dev_zero_in_runs(h: Harness) -> Case:
    import os

    c = Case("a FIFO and a link to /dev/zero named as episodes in runs/", "the list is made at once, both are listed "
             "unreadable, the stream goes on")  # fmt: skip
    runs = Path(h.cell.config.runs_dir)
    runs.mkdir(parents=True, exist_ok=True)
    fifo, zero = (
        runs / f"20990101-000000-000000000_fifo{EPISODE_SUFFIX}",
        runs / f"20990101-000000-000000001_zero{EPISODE_SUFFIX}",
    )
    os.mkfifo(fifo)
    zero.symlink_to("/dev/zero")
    try:
        frames = h.app.frames_pushed
        started = time.monotonic()
        h.app.refresh_episodes()
        took = time.monotonic() - started
        infos = {i.path.name: i for i in h.app._episodes.list()}
        unreadable = all(infos.get(p.name) is not None and infos[p.name].outcome == "unreadable" for p in (fifo, zero))
        streaming = wait_for(lambda: h.app.frames_pushed > frames + 3, 10)
    finally:
        fifo.unlink()
        zero.unlink()
    c.held = took < 5 and unreadable and streaming
    c.seen = f"listed in {took:.2f} s; both unreadable: {unreadable}; frames went on: {streaming}"
    return c


def _handshake_status(port: int, host: str) -> int:
    """The HTTP status a websocket handshake to 127.0.0.1:``port`` with Host ``host`` gets (a DNS-rebinding page
    sends its own domain's name as the Host)."""
    import base64
    import os
    import socket

    key = base64.b64encode(os.urandom(16)).decode()
    request = (
        f"GET / HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: "
        f"{key}\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: viser-v{viser.__version__}\r\n\r\n"
    )
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(request.encode())
        return int(s.recv(4096).split(b" ", 2)[1])


def case_rebinding_on_a_wildcard_bind(h: Harness) -> Case:
    c = Case("a DNS-rebinding handshake to a server bound to every address", "refused (403); the names it was given "
             "(--allow-host) are accepted")  # fmt: skip
    from app.browser import free_port
    from app.origin import OriginGuard

    server = OriginGuard("0.0.0.0", allow_hosts=("robot-7.lab",)).serve(free_port(), verbose=False)
    try:
        port = server.get_port()
        evil, named, local = (_handshake_status(port, f"{name}:{port}") for name in ("evil.example", "robot-7.lab",
                                                                                     "localhost"))  # fmt: skip
    finally:
        server.stop()
    c.held = evil == 403 and named == 101 and local == 101
    c.seen = f"Host evil.example: {evil}; robot-7.lab: {named}; localhost: {local}"
    return c


def case_port_taken_and_token_file(h: Harness) -> Case:
    c = Case(
        "the app started on a port another holds, and with a FIFO as its token file",
        "it exits 2 saying the "
        "port is taken (it moved to the next one before); the FIFO is refused at once, without blocking",
    )
    import contextlib
    import io
    import os

    from app import network
    from app.server import Args, start

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = start(Args(port=h.port, runs_dir=Path(tempfile.mkdtemp(prefix="ajar-bench-")), prior="heuristic"))
    fifo = Path(tempfile.mkdtemp(prefix="ajar-bench-")) / "token"
    os.mkfifo(fifo)
    answer: list[str] = []

    def read() -> None:
        try:
            network.operator_token(None, fifo)
            answer.append("accepted")
        except ValueError as refused:
            answer.append(str(refused))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    reader.join(5)
    if reader.is_alive():  # blocked on the FIFO: let it go
        with open(fifo, "w"):
            pass
    fifo.unlink()
    c.held = code == 2 and "taken" in err.getvalue() and bool(answer) and answer[0] != "accepted"
    c.seen = f"exit {code}: {err.getvalue().strip()[:120]!r}; token FIFO: {answer[0][:100] if answer else 'blocked'!r}"
    return c


BENCH_MJCF = """<mujoco model="bench-door">
  <worldbody>
    <body name="frame" pos="0 0 0.5">
      <geom type="box" size="0.2 0.02 0.3"/>
      <body name="door" pos="0 -0.05 0">
        <joint name="hinge" type="hinge" axis="0 0 1" pos="-0.2 0 0" range="0 1.5"/>
        <geom type="box" size="0.2 0.01 0.3"/>
        <body name="handle" pos="0.15 -0.03 0"><geom type="box" size="0.01 0.01 0.05"/></body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""
"""A one-door MJCF model: the app compiles it into this user's model cache."""


def case_foreign_model_cache(h: Harness) -> Case:
    c = Case("the app started on an MJCF model with a model cache any user may write to", "it exits 2 naming the "
             "folder and what to do, no traceback; a private cache loads the model")  # fmt: skip
    import contextlib
    import io
    import os

    from app.server import Args, model_scene

    work = Path(tempfile.mkdtemp(prefix="ajar-bench-"))
    model = work / "door.xml"
    model.write_text(BENCH_MJCF)
    cache = work / "xdg" / "ajar" / "mjcf"
    cache.mkdir(parents=True)
    cache.chmod(0o777)
    before = os.environ.get("XDG_CACHE_HOME")
    os.environ["XDG_CACHE_HOME"] = str(work / "xdg")
    try:
        err = io.StringIO()
        try:
            model_scene(Args(mjcf=model))
            refused = ""
        except ValueError as error:  # what main() prints before it exits 2
            refused = str(error)
        cache.chmod(0o700)
        with contextlib.redirect_stderr(err):
            first, _ = model_scene(Args(mjcf=model))
    finally:
        if before is None:
            os.environ.pop("XDG_CACHE_HOME", None)
        else:
            os.environ["XDG_CACHE_HOME"] = before
        shutil.rmtree(work, ignore_errors=True)
    c.held = str(cache) in refused and "chmod 700" in refused and first is not None
    c.seen = f"refused: {refused[:140]!r}; private cache loads: {first is not None}"
    return c


def case_disk_floor(h: Harness) -> Case:
    from pipeline.recording.episode import MIN_FREE_MB

    c = Case(f"a click with under {MIN_FREE_MB} MB free on the runs disk", "refused with a message saying so; no trial "
             "starts, the arm does not move")  # fmt: skip
    from collections import namedtuple

    h.idle(60)
    h.cell.reset().result(timeout=120)
    usage = namedtuple("usage", "total used free")
    original = shutil.disk_usage
    shutil.disk_usage = lambda path: usage(10**12, 10**12 - 50 * 10**6, 50 * 10**6)
    trials, t_press = h.cell._trials, time.monotonic()
    try:
        h.operator.send(press(h.panels.click_target))
        said = wait_for(lambda: "MB free" in h.panels._fields.get("message", ""), 60)
        h.idle(60)
    finally:
        shutil.disk_usage = original
    moved = any(moving for t, _, moving in list(h.commands.entries) if t > t_press)
    c.held = said and h.cell._trials == trials and not moved
    message = h.panels._fields.get("message", "")
    c.seen = f"message: {message[:120]!r}; trials started {h.cell._trials - trials}; arm moved: {moved}"
    return c


def case_pusher_exception(h: Harness) -> Case:
    c = Case("the pusher's hold watch raising three times", "logged; the stream goes on")
    import app.server as server_module

    original, raised = server_module._end_abandoned_hold, []

    def broken(app) -> None:
        if len(raised) < 3:
            raised.append(1)
            raise RuntimeError("injected by bench.adversarial")
        original(app)

    server_module._end_abandoned_hold = broken
    try:
        frames = h.app.frames_pushed
        went_on = wait_for(lambda: len(raised) == 3 and h.app.frames_pushed > frames + 10, 20)
    finally:
        server_module._end_abandoned_hold = original
    c.held = went_on and h.app._pusher.is_alive()
    c.seen = f"raised {len(raised)} times; frames after: {h.app.frames_pushed - frames}; pusher alive: " \
             f"{h.app._pusher.is_alive()}"  # fmt: skip
    return c


def case_kiosk_toggled_during_a_trial(h: Harness) -> Case:
    c = Case("the kiosk switched off and on five times during its trial", "one demo loop, one trial at a time")
    h.idle(60)
    loops: list[int] = []
    done = threading.Event()

    def count() -> None:
        while not done.is_set():
            loops.append(sum(t.name == "ajar-kiosk" for t in threading.enumerate()))
            time.sleep(0.005)

    counter = threading.Thread(target=count, daemon=True)
    counter.start()
    trials = h.app.demo.trials
    h.operator.send(update(h.panels.auto, value=True))
    started = wait_for(lambda: h.cell.state == "pull", 120)
    for _ in range(5):
        h.operator.send(update(h.panels.auto, value=False))
        time.sleep(0.35)  # past the debounce
        h.operator.send(update(h.panels.auto, value=True))
        time.sleep(0.35)
    wait_for(lambda: h.app.demo.trials > trials + 1, 120)
    h.operator.send(update(h.panels.auto, value=False))
    h.watcher.send(press(h.panels.stop))
    h.idle(120)
    done.set()
    counter.join()
    c.held = started and max(loops) == 1
    c.seen = f"trial reached its pull: {started}; demo loops at once, at most: {max(loops)}; demo trials " \
             f"{h.app.demo.trials - trials}"  # fmt: skip
    return c


# ------------------------------------------------------------------------------------------------ the soak
def prefill_runs(runs_dir: Path, n: int, template: Path) -> list[Path]:
    """``n`` copies of the episode ``template`` under ``runs_dir`` (named as the recorder names them), a file that
    is not an episode and a dangling link. Returns the copies."""
    runs_dir.mkdir(parents=True, exist_ok=True)
    lines = template.read_text().splitlines(keepends=True)
    text = "".join(lines[:40] + lines[-1:])  # its start, its first events and its end: a short, valid episode
    copies = []
    for k in range(n):
        path = runs_dir / f"20260101-000000-{k:09d}_prefilled-{k}{EPISODE_SUFFIX}"
        path.write_text(text)
        copies.append(path)
    (runs_dir / f"20260101-000001-000000000_bad{EPISODE_SUFFIX}").write_text('["not an object"]\n{garbage\n')
    (runs_dir / f"20260101-000002-000000000_dangling{EPISODE_SUFFIX}").symlink_to(runs_dir / "gone-for-good")
    return copies


def soak(trials: int, prefill: int, work: Path, template: Path) -> Case:
    c = Case(f"a {trials}-trial kiosk soak, runs/ pre-filled with {prefill} episodes, a bad file and a dangling link",
             "every trial ends, memory grows <= 10 % after the warm-up, no thread is left behind, no episode is lost, "
             "the bad file and the link are listed as unreadable")  # fmt: skip
    from tqdm import tqdm

    from app.browser import free_port
    from app.origin import OriginGuard
    from app.server import OperatorApp
    from sim.cell import CellConfig, TrialEnded

    class Ends:
        count = 0
        rss: list[float] = []

        def __call__(self, event) -> None:
            if isinstance(event, TrialEnded):
                Ends.count += 1
                Ends.rss.append(round(rss_mb()))

    runs = work / "soak-runs"
    copies = prefill_runs(runs, prefill, template)
    server = OriginGuard("127.0.0.1").serve(free_port(), verbose=False)
    # every episode kept (the app's default keeps the newest 200, sim.cell.RUNS_KEEP): the list must cope with the
    # 5000 pre-filled ones and the trials', and a missing one is lost, not pruned
    config = CellConfig(runs_dir=runs, real_time=False, base=BENCH_BASE, runs_keep=None)
    app = OperatorApp(server, config, token=TOKEN)
    try:
        app.cell.wait_idle(120)
        app.cell.subscribe(Ends())
        app.demo.pause = 0.2
        app.demo.start()
        warm = max(2, trials // 10) if trials >= 50 else max(1, trials // 2)  # the caches fill in the first trials
        rss0 = threads0 = parts0 = None
        bar = tqdm(total=trials, desc="kiosk soak", file=sys.stderr)
        deadline = time.monotonic() + 120 * trials
        while bar.n < trials and time.monotonic() < deadline:
            time.sleep(0.5)
            if min(trials, Ends.count) > bar.n:
                bar.update(min(trials, Ends.count) - bar.n)
            if rss0 is None and bar.n >= warm:
                rss0, threads0 = rss_mb(), threading.active_count()
                parts0 = {k: round(rss_mb(k)) for k in RSS_PARTS}
        done = bar.n
        bar.close()
        app.demo.stop()
        app.cell.wait_idle(300)
        time.sleep(1.0)
        rss1, threads1 = rss_mb(), threading.active_count()
        parts1 = {k: round(rss_mb(k)) for k in RSS_PARTS}
        app.refresh_episodes()
        infos = app._episodes.list()
        unreadable = [i for i in infos if i.outcome == "unreadable"]
        recorded = [p for p in runs.glob(f"*{EPISODE_SUFFIX}") if "prefilled" not in p.name and p.is_file()
                    and "_bad" not in p.name]  # fmt: skip
        lost = sum(not p.exists() for p in copies) + max(0, Ends.count - len(recorded))
        listed_all = len(infos) == len(list(runs.glob(f"*{EPISODE_SUFFIX}")))
        opened = sum(s.success for _, s in list(app.demo.results)[-done:])
    finally:
        app.shutdown()
        server.stop()
    growth = 100 * (rss1 - rss0) / rss0 if rss0 else float("nan")
    c.figures = {"trials": done, "opened": opened, "rss_warm_mb": rss0, "rss_end_mb": rss1,
                 "soak_memory_growth_pct": growth, "soak_threads_growth": (threads1 - threads0) if threads0 else None,
                 "episodes_lost": lost, "unreadable_listed": len(unreadable), "rss_mb_per_trial": Ends.rss,
                 "rss_parts_warm_mb": parts0 if rss0 else None, "rss_parts_end_mb": parts1}  # fmt: skip
    c.held = (done == trials and growth <= 10.0 and threads0 is not None and threads1 <= threads0 and lost == 0
              and len(unreadable) >= 2 and listed_all)  # fmt: skip
    c.seen = (f"{done}/{trials} trials ({opened} opened), RSS {rss0:.0f} -> {rss1:.0f} MB ({growth:+.1f} %), threads "
              f"{threads0} -> {threads1}, episodes lost {lost}, unreadable listed {len(unreadable)}, all listed: "
              f"{listed_all}")  # fmt: skip
    return c


# ------------------------------------------------------------------------------------------------ main
def interactive_cases(h: Harness) -> list[Case]:
    """The cases on one running app, in an order where each leaves the cell as the next needs it."""
    order = [case_crafted_updates, case_bad_values, case_share_and_origin, case_malformed_clicks,
             case_watcher_take_control, case_watcher_stop_mid_pull, case_stop_while_parking,
             case_stop_while_segmenting, case_stop_after_kiosk_reset, case_space_bar_stop_in_chromium,
             case_nan_force, case_recorder_oserror, case_floods, case_operator_leaves_during_hold,
             case_security_headers, case_malformed_frames, case_big_message, case_watchers_fill_the_slots,
             case_idle_sockets, case_camera_flood, case_gui_flood, case_click_flood, case_stop_during_the_retreat,
             case_hand_left_on_a_spring_loaded_door, case_fifo_and_dev_zero_in_runs, case_rebinding_on_a_wildcard_bind,
             case_port_taken_and_token_file, case_foreign_model_cache, case_disk_floor, case_pusher_exception,
             case_kiosk_toggled_during_a_trial]  # fmt: skip
    cases = []
    for run in order:
        started = time.monotonic()
        try:
            case = run(h)
        except Exception as err:  # noqa: BLE001 -- a case that crashes did not hold; the others still run
            log.exception("case %s crashed", run.__name__)
            case = Case(run.__name__, "(crashed)", False, f"crashed: {err!r}")
        case.figures["wall_s"] = round(time.monotonic() - started, 1)
        print(f"[{'held' if case.held else 'FAILED'}] {case.name}: {case.seen}", file=sys.stderr, flush=True)
        cases.append(case)
    return cases


def record_template(runs_dir: Path) -> Path:
    """One unpaced trial (the cabinet's sliding door) recorded under ``runs_dir``: the episode the soak's pre-filled
    copies are made of when no interactive case ran."""
    from sim.cell import Cell, CellConfig, SceneChoice

    with Cell(CellConfig(scene=SceneChoice("cabinet", 0, 3), runs_dir=runs_dir, real_time=False,
                         base=BENCH_BASE)) as cell:  # fmt: skip
        cell.run_click(handle=3)
    return next(p for p in sorted(runs_dir.glob(f"*{EPISODE_SUFFIX}")) if p.stat().st_size > 0)


def main(args: Args) -> dict:
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    if not (args.cases or args.soak):
        raise SystemExit("--no-cases --no-soak leaves nothing to run")
    trials, prefill = (10, 500) if args.quick else (args.soak_trials, args.prefill)
    work = Path(tempfile.mkdtemp(prefix="ajar-adversarial-"))
    started = time.monotonic()
    cases: list[Case] = []
    soaked = None
    try:
        if args.cases:
            h = Harness(work / "runs", hold_grace=args.hold_grace)
            try:
                cases = interactive_cases(h)
            finally:
                h.close()
        if args.soak:
            template = next((p for p in sorted((work / "runs").glob(f"*{EPISODE_SUFFIX}")) if p.stat().st_size > 0),
                            None) if args.cases else record_template(work / "runs")  # fmt: skip
            if template is None:
                raise RuntimeError("no episode was recorded by the interactive cases: nothing to pre-fill runs/ with")
            soaked = soak(trials, prefill, work, template)
            print(f"[{'held' if soaked.held else 'FAILED'}] {soaked.name}: {soaked.seen}", file=sys.stderr, flush=True)
            cases.append(soaked)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    summary = summarize(cases, soaked)
    summary.update({
        "quick": args.quick,
        "wall_s": round(time.monotonic() - started),
        "command": "python -m bench.adversarial"
        + (" --quick" if args.quick else f" --soak-trials {trials} --prefill {prefill}" if args.soak else "")
        + ("" if args.cases else " --no-cases") + ("" if args.soak else " --no-soak"),
        "cases": [asdict(c) for c in cases],
    })  # fmt: skip
    RESULTS.mkdir(exist_ok=True)
    name = results_name("adversarial", args.quick)
    if not args.quick and not args.cases:
        name = f"adversarial_soak_{trials}trials_{prefill}episodes"
    elif not args.quick and not args.soak:
        name = "adversarial_cases"
    elif not args.quick and (trials, prefill) != (Args.soak_trials, Args.prefill):  # a partial run: its own name
        name = f"adversarial_partial_{trials}trials_{prefill}episodes"
    (RESULTS / f"{name}.json").write_text(json.dumps(summary, indent=1, default=str))
    print(json.dumps({k: v for k, v in summary.items() if k != "cases"}, default=str))
    return summary


def summarize(cases: list[Case], soaked: Case | None) -> dict:
    """The JSON's figures over ``cases`` (the soak's, ``soaked``, among them or None)."""
    latencies = [c.figures.get("stop_latency_ms") for c in cases if "stop_latency_ms" in c.figures]
    soak_figures = soaked.figures if soaked is not None else {}
    figures = {k: v for c in cases for k, v in c.figures.items()}
    floods = {c.figures["flood"]: c.figures["stop_latency_ms"] for c in cases if "flood" in c.figures}
    return {
        "cases_tried": len(cases),
        "cases_held_fraction": sum(c.held for c in cases) / len(cases),
        "stop_latency_ms_max": None if not latencies or None in latencies else max(latencies),
        "stop_latency_ms_under_floods": floods,
        "big_message_rss_growth_mb": figures.get("big_message_rss_growth_mb"),
        "idle_sockets_operator_ok": figures.get("idle_sockets_operator_ok"),
        "soak_memory_growth_pct": soak_figures.get("soak_memory_growth_pct"),
        "soak_threads_growth": soak_figures.get("soak_threads_growth"),
        "episodes_lost": soak_figures.get("episodes_lost"),
    }


if __name__ == "__main__":
    summary = main(tyro.cli(Args))
    sys.exit(0 if summary["cases_held_fraction"] == 1.0 else 1)
