"""Operator-app benchmark: click-to-first-estimate latency, camera stream rate, and the server's CPU with 0, 1 and 3
connected clients, on the real app (app.server.OperatorApp in this process, the simulation paced to real time).

Two kinds of client, because this machine has two cores and no GPU:

- stream clients: websocket connections speaking viser's protocol that receive everything a browser receives and
  render nothing -- what browsers on other machines (an operator's laptop, a kiosk screen) cost this server. The
  server figures (stream_fps, cpu_1_client, cpu_3_clients) are measured with them, over scripted-click trials.
- a real browser: Debian's Chromium, WebGL on SwiftShader, on the same two cores as the server. It clicks the
  door's handle on the camera image; click_to_estimate_s is from its mouse click to the page showing the first
  estimate (the status field #ajar-joint filled in). Its stream rate is reported too (it competes for the CPU).

- stream_fps: camera frames the server sent per second of wall time during a trial.
- cpu_*: this process's CPU time over wall time during a trial [% of one core] (browsers are other processes).
- opened: 1 when every trial (browser clicks included) opened the door >= 90 % of its range.

Run from the repo root:  .venv/bin/python -m bench.app [--door 3] [--trials 3]
Progress on stderr; stdout ends with one JSON line. Writes bench/results/app.md and app_screenshot.png.
"""

from __future__ import annotations

import asyncio
import json
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from bench import results_name

RESULTS = Path(__file__).parent / "results"


@dataclass
class Args:
    door: int = 3
    """The cabinet door each trial opens (3: the sliding door, the one vision alone gets wrong)."""
    trials: int = 3
    """Trials per client count (the latency is the median over all of them)."""
    quick: bool = False
    """One trial per client count; writes quick/app.md, never the full run's app.md and screenshot."""


def _log(*args) -> None:
    print(*args, file=sys.stderr, flush=True)


class _Meter:
    """Process CPU, frames pushed and robot time over an interval."""

    def __init__(self, app) -> None:
        self.app = app
        self.wall, self.cpu, self.frames = time.monotonic(), time.process_time(), app.frames_pushed
        self.robot_time = app.session.world.time

    def read(self) -> dict:
        """cpu [% of one core], fps [frames pushed per wall second], real_time [robot seconds per wall second: the
        session streams stream_fps per robot second, so fps is at most stream_fps times this]."""
        wall = time.monotonic() - self.wall
        return {"cpu": 100 * (time.process_time() - self.cpu) / wall,
                "fps": (self.app.frames_pushed - self.frames) / wall,
                "real_time": (self.app.session.world.time - self.robot_time) / wall}  # fmt: skip


class _StreamClient:
    """A websocket client of the viser server that receives everything and renders nothing (its own thread)."""

    def __init__(self, port: int) -> None:
        self.port, self.messages, self.bytes = port, 0, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self._thread.start()

    async def _run(self) -> None:
        import viser
        import websockets

        url = f"ws://127.0.0.1:{self.port}"
        async with websockets.connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None) as ws:
            while not self._stop.is_set():
                try:
                    message = await asyncio.wait_for(ws.recv(), timeout=0.2)
                except TimeoutError:
                    continue
                self.messages += 1
                self.bytes += len(message)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def _scripted_trial(app, door: int) -> dict:
    from app.session import SceneChoice

    app.session.reset(SceneChoice("cabinet", 0, door)).result(timeout=60)
    app.session.wait_idle(60)
    meter = _Meter(app)
    summary = app.session.run_click(handle=door)
    return {"opened": int(summary.success), **meter.read(), "latency": float("nan")}


def _browser_trial(app, page, client, door: int) -> dict:
    from app.browser import screen_point, wait_until
    from app.session import SceneChoice
    from sim.segmentation import click_pixel
    from sim.trial import emulated_click

    app.session.reset(SceneChoice("cabinet", 0, door)).result(timeout=60)
    app.session.wait_idle(60)
    page.wait_for_function("document.querySelector('#ajar-joint')?.textContent === '-'", timeout=30_000)
    page.wait_for_timeout(1500)
    snapshot = app.snapshot
    uv = click_pixel(app.depth_frame, emulated_click(app.session.world, door, np.random.default_rng(0)))
    uv = (uv[0] / snapshot.scale, uv[1] / snapshot.scale)
    before = app.session._trials
    meter = _Meter(app)
    clicked = time.monotonic()
    page.mouse.click(*screen_point(app.view, client.camera, uv))
    page.wait_for_function("document.querySelector('#ajar-joint')?.textContent !== '-'", timeout=30_000)
    latency = time.monotonic() - clicked
    wait_until(lambda: app.session._trials > before and not app.session.busy, 240, "the trial to end")
    figures = meter.read()
    summary = app.session.last_summary
    return {"opened": int(summary.success and summary.part_index == door), **figures, "latency": latency}


def main(args: Args) -> dict:
    from playwright.sync_api import sync_playwright

    from app.browser import VIEWPORT, free_port, launch_chromium, wait_until
    from app.origin import OriginGuard
    from app.server import OperatorApp
    from app.session import SceneChoice, SessionConfig

    server = OriginGuard("127.0.0.1").serve(free_port(), verbose=False)
    app = OperatorApp(server, SessionConfig(scene=SceneChoice("cabinet", 0, args.door)))
    app.session.wait_idle(60)
    url = app.operator_url()  # the page that operates (the token in its websocket address)
    trials = 1 if args.quick else args.trials
    rows = []
    try:
        for clients in (0, 1, 3):
            streams = [_StreamClient(server.get_port()) for _ in range(clients)]
            # (viser lists a client only once it sends something; these only listen)
            wait_until(lambda c=streams: all(s.messages > 0 for s in c), 30, f"{clients} stream clients to receive")
            for _ in range(trials):
                received = [(c.messages, c.bytes) for c in streams]
                start = time.monotonic()
                row = _scripted_trial(app, args.door)
                wall = time.monotonic() - start
                row["client"] = "stream"
                row["clients"] = clients
                row["kb_per_s"] = (
                    min((c.bytes - b) / wall / 1e3 for c, (_, b) in zip(streams, received, strict=True))
                    if streams else 0.0
                )  # fmt: skip
                rows.append(row)
                _log(row)
            for c in streams:
                c.close()
        with sync_playwright() as pw:
            browser = launch_chromium(pw)
            page = browser.new_page(viewport=VIEWPORT)
            page.goto(url)
            wait_until(lambda: len(server.get_clients()) == 1, 30, "the browser to connect")
            operator = next(iter(server.get_clients().values()))
            page.locator("#ajar-status").wait_for(timeout=30_000)
            wait_until(lambda: operator.camera.image_height > 0, 30, "the browser's camera")
            page.wait_for_timeout(3000)
            for _ in range(trials):
                row = _browser_trial(app, page, operator, args.door)
                row["client"], row["clients"], row["kb_per_s"] = "chromium", 1, float("nan")
                rows.append(row)
                _log(row)
            RESULTS.mkdir(exist_ok=True)
            if not args.quick:
                page.screenshot(path=str(RESULTS / "app_screenshot.png"))
            browser.close()
    finally:
        app.shutdown()
        server.stop()

    def median(key: str, client: str, clients: int) -> float:
        return float(np.median([r[key] for r in rows if r["client"] == client and r["clients"] == clients]))

    browser_rows = [r for r in rows if r["client"] == "chromium"]
    summary = {
        "opened": int(all(r["opened"] for r in rows)),
        "trials": len(rows),
        "click_to_estimate_s": float(np.median([r["latency"] for r in browser_rows])),
        "click_to_estimate_max_s": float(np.max([r["latency"] for r in browser_rows])),
        "stream_fps": min(median("fps", "stream", 1), median("fps", "stream", 3)),
        "stream_fps_0_clients": median("fps", "stream", 0),
        "stream_fps_3_clients": median("fps", "stream", 3),
        "stream_fps_chromium_same_cpu": median("fps", "chromium", 1),
        "cpu_0_clients": median("cpu", "stream", 0),
        "cpu_1_client": median("cpu", "stream", 1),
        "cpu_3_clients": median("cpu", "stream", 3),
        "cpu_chromium_same_cpu": median("cpu", "chromium", 1),
        "real_time_0_clients": median("real_time", "stream", 0),
        "real_time_3_clients": median("real_time", "stream", 3),
        "real_time_chromium_same_cpu": median("real_time", "chromium", 1),
    }
    lines = [
        "# bench.app: the operator app's latency, stream rate and CPU",
        "",
        f"Door {args.door} of the ambiguous cabinet, {trials} trials per row kind, this 2-core CPU. Stream",
        "clients receive all a browser receives and render nothing (a browser on another machine); the Chromium rows",
        "are a real browser (SwiftShader WebGL) on the same two cores as the server, clicking the handle on the camera",
        "image. CPU: the server process, % of one core, during the trial. Real time: robot seconds simulated per wall",
        "second (the session streams 15 frames per robot second, so the stream rate is at most 15 times this).",
        f"Command: `.venv/bin/python -m bench.app{' --quick' if args.quick else ''}`.",
        "",
        "| client | clients | opened | click to first estimate [s] | stream [fps] | real time | received per client"
        " [kB/s] | server CPU [%] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        latency = "-" if np.isnan(r["latency"]) else f"{r['latency']:.2f}"
        kb = "-" if np.isnan(r["kb_per_s"]) else f"{r['kb_per_s']:.0f}"
        lines.append(
            f"| {r['client']} | {r['clients']} | {r['opened']} | {latency} | {r['fps']:.1f} | {r['real_time']:.2f} "
            f"| {kb} | {r['cpu']:.0f} |"
        )
    lines += ["", "Summary: `" + json.dumps(summary) + "`", ""]
    (RESULTS / f"{results_name('app', args.quick)}.md").write_text("\n".join(lines))
    print("\n".join(lines))
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main(tyro.cli(Args))
