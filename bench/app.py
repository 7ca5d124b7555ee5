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
- the operator view, in Chromium at 1400 x 850 and 1920 x 1080 during a trial (app.browser.view_layout):
  camera_view_fraction (the share of the window the camera image covers), camera_view_occluded_fraction (the share
  of it another element covers, by the page's hit test), plots_in_view (1 when the twist, force and theta plots are
  whole in the window and on top, no scrolling), and the stream's age the page shows.

Run from the repo root:  .venv/bin/python -m bench.app [--door 3] [--trials 3] [--quick]
Progress on stderr; stdout ends with one JSON line. Writes bench/results/app.md and a screenshot per window size
(app_1400x850.png, app_1920x1080.png) during a trial; --quick writes them under bench/results/quick/.
"""

from __future__ import annotations

import asyncio
import json
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from bench import results_name

RESULTS = Path(__file__).parent / "results"


@dataclass
class Args:
    door: int = 3
    """The cabinet door each trial opens (3: the sliding door, the one vision alone gets wrong)."""
    base: Literal["fixed", "mobile"] = "fixed"
    """The robot (sim.cell.CellConfig.base). The app's default is "mobile"; the committed figures were measured on
    the fixed robot, which this bench keeps so that they stay comparable run to run."""
    trials: int = 3
    """Trials per client count (the latency is the median over all of them)."""
    quick: bool = False
    """One trial per client count; writes quick/app.md, never the full run's app.md and screenshot."""
    stream_fps: float | None = None
    """[Hz] the stream's rate (default: sim.cell.CellConfig's)."""
    stream_scale: float | None = None
    """The stream's resolution over the camera's (default: sim.cell.CellConfig's, 1 = the full 640 x 480)."""


def _log(*args) -> None:
    print(*args, file=sys.stderr, flush=True)


class _Meter:
    """Process CPU, frames pushed and robot time over an interval."""

    def __init__(self, app) -> None:
        self.app = app
        self.wall, self.cpu, self.frames = time.monotonic(), time.process_time(), app.frames_pushed
        self.robot_time = app.cell.world.time

    def read(self) -> dict:
        """cpu [% of one core], fps [frames pushed per wall second], real_time [robot seconds per wall second: the
        cell streams stream_fps per robot second, so fps is at most stream_fps times this]."""
        wall = time.monotonic() - self.wall
        return {"cpu": 100 * (time.process_time() - self.cpu) / wall,
                "fps": (self.app.frames_pushed - self.frames) / wall,
                "real_time": (self.app.cell.world.time - self.robot_time) / wall}  # fmt: skip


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
    from sim.cell import SceneChoice

    app.cell.reset(SceneChoice("cabinet", 0, door)).result(timeout=60)
    app.cell.wait_idle(60)
    meter = _Meter(app)
    summary = app.cell.run_click(handle=door)
    return {"opened": int(summary.success), **meter.read(), "latency": float("nan")}


VIEWPORTS = ((1400, 850), (1920, 1080))
"""Browser windows the operator view is measured in (width, height) [CSS px]."""


def _browser_trial(app, page, client, door: int, screenshot: Path | None = None) -> dict:
    """One trial from a click in the browser; with ``screenshot``, the view is measured (and saved there) while the
    part is being pulled."""
    from app.browser import screen_point, view_layout, wait_until
    from sim.cell import SceneChoice
    from sim.segmentation import click_pixel
    from sim.trial import emulated_click

    app.cell.reset(SceneChoice("cabinet", 0, door)).result(timeout=60)
    app.cell.wait_idle(60)
    page.wait_for_function("document.querySelector('#ajar-joint')?.textContent === '-'", timeout=30_000)
    page.wait_for_timeout(1500)
    snapshot = app.snapshot
    uv = click_pixel(app.depth_frame, emulated_click(app.cell.world, door, np.random.default_rng(0)))
    uv = (uv[0] / snapshot.scale, uv[1] / snapshot.scale)
    before = app.cell._trials
    app.click_stages_ms.clear()  # this click's stages are then the first (the history is bounded: server.HISTORY)
    meter = _Meter(app)
    clicked = time.monotonic()
    page.mouse.click(*screen_point(app.view, client.camera, uv))
    page.wait_for_function("document.querySelector('#ajar-joint')?.textContent !== '-'", timeout=30_000)
    latency = time.monotonic() - clicked
    stages = app.click_stages_ms[0] if app.click_stages_ms else {}
    received, shown = app.click_times[-1] if app.click_times else (float("nan"), None)
    server_s = (shown - received) if shown is not None else float("nan")  # the click's arrival to the push
    layout = {}
    if screenshot is not None:
        wait_until(lambda: app.cell.state == "pull", 60, "the pull")
        page.wait_for_timeout(4000)  # the estimate and the plots a few seconds into the pull
        layout = view_layout(page, app.view, client.camera)
        screenshot.parent.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(screenshot))
    wait_until(lambda: app.cell._trials > before and not app.cell.busy, 240, "the trial to end")
    figures = meter.read()
    summary = app.cell.last_outcome
    return {"opened": int(summary.success and summary.part_index == door), **figures, "latency": latency,
            "layout": layout, "prior_s": stages.get("prior", float("nan")) / 1e3, "server_s": server_s,
            "segment_s": stages.get("segment", float("nan")) / 1e3}  # fmt: skip


def main(args: Args) -> dict:
    from app.browser import free_port
    from app.origin import OriginGuard
    from app.server import OperatorApp
    from sim.cell import CellConfig, SceneChoice

    server = OriginGuard("127.0.0.1").serve(free_port(), verbose=False)
    stream = {k: v for k, v in (("stream_fps", args.stream_fps), ("stream_scale", args.stream_scale)) if v is not None}
    app = OperatorApp(server, CellConfig(scene=SceneChoice("cabinet", 0, args.door), base=args.base, **stream))
    app.cell.wait_idle(60)
    trials = 1 if args.quick else args.trials
    try:
        rows = _stream_rows(app, server, args.door, trials)
        browser_rows, views = _browser_rows(app, server, args, trials)
        rows += browser_rows
    finally:
        app.shutdown()
        server.stop()
    summary = _summary(rows, views, app.cell.config)
    lines = _lines(args, trials, rows, views, summary)
    variant = "".join(f"_{k.removeprefix('stream_')}{v:g}" for k, v in stream.items())  # never the default's file
    (RESULTS / f"{results_name('app' + variant, args.quick)}.md").write_text("\n".join(lines))
    print("\n".join(lines))
    print(json.dumps(summary))
    return summary


def _stream_rows(app, server, door: int, trials: int) -> list[dict]:
    """Scripted trials with 0, 1 and 3 stream clients listening (what a browser receives, rendering nothing)."""
    from app.browser import wait_until

    rows = []
    for clients in (0, 1, 3):
        streams = [_StreamClient(server.get_port()) for _ in range(clients)]
        # (viser lists a client only once it sends something; these only listen)
        wait_until(lambda c=streams: all(s.messages > 0 for s in c), 30, f"{clients} stream clients to receive")
        for _ in range(trials):
            received = [(c.messages, c.bytes) for c in streams]
            start = time.monotonic()
            row = _scripted_trial(app, door)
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
    return rows


def _browser_rows(app, server, args: Args, trials: int) -> tuple[list[dict], dict[str, dict]]:
    """Trials clicked in a real Chromium at each of VIEWPORTS, and the operator view's layout per window."""
    from playwright.sync_api import sync_playwright

    from app.browser import launch_chromium, wait_for_camera_view, wait_until

    url = app.operators.url()  # the page that operates (the token in its websocket address)
    rows, views = [], {}
    with sync_playwright() as pw:
        browser = launch_chromium(pw)
        for size in VIEWPORTS:
            name = f"{size[0]}x{size[1]}"
            before = set(server.get_clients())
            page = browser.new_page(viewport={"width": size[0], "height": size[1]})
            page.goto(url)
            wait_until(lambda b=before: set(server.get_clients()) - b, 30, "the browser to connect")
            (client_id,) = set(server.get_clients()) - before
            operator = server.get_clients()[client_id]
            page.locator("#ajar-banner").wait_for(timeout=30_000)
            wait_for_camera_view(app, operator, size)
            page.wait_for_timeout(9500)  # viser's software-WebGL warning has closed itself (static/ajar.js)
            for k in range(trials):
                shot = RESULTS / f"{results_name(f'app_{name}', args.quick)}.png" if k == 0 else None
                row = _browser_trial(app, page, operator, args.door, shot)
                row["client"], row["clients"], row["kb_per_s"], row["window"] = "chromium", 1, float("nan"), name
                if row["layout"]:
                    views[name] = row["layout"]
                rows.append(row)
                _log({k: v for k, v in row.items() if k != "layout"})
            page.close()
        browser.close()
    return rows, views


def _summary(rows: list[dict], views: dict[str, dict], config) -> dict:
    """The bench's JSON fields: medians per client kind and count, the click's stages, the view's layout."""

    def median(key: str, client: str, clients: int) -> float:
        return float(np.median([r[key] for r in rows if r["client"] == client and r["clients"] == clients]))

    browser_rows = [r for r in rows if r["client"] == "chromium"]
    summary = {
        "opened": int(all(r["opened"] for r in rows)),
        "trials": len(rows),
        "click_to_estimate_s": float(np.median([r["latency"] for r in browser_rows])),
        "click_to_estimate_max_s": float(np.max([r["latency"] for r in browser_rows])),
        "stream_fps": min(median("fps", "stream", 1), median("fps", "stream", 3)),
        "stream_scale": config.stream_scale,
        "stream_fps_configured": config.stream_fps,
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
        "click_server_s": float(np.median([r["server_s"] for r in browser_rows])),
        "click_prior_s": float(np.median([r["prior_s"] for r in browser_rows])),
        "click_segment_s": float(np.median([r["segment_s"] for r in browser_rows])),
        "click_prior_share": float(np.median([r["prior_s"] / r["latency"] for r in browser_rows])),
        "camera_view_fraction": min(v["camera_view_fraction"] for v in views.values()),
        "camera_view_occluded_fraction": max(v["camera_view_occluded_fraction"] for v in views.values()),
        "plots_in_view": min(v["plots_in_view"] for v in views.values()),
    }
    for name, v in views.items():
        summary[f"camera_view_fraction_{name}"] = v["camera_view_fraction"]
        summary[f"camera_view_occluded_fraction_{name}"] = v["camera_view_occluded_fraction"]
        summary[f"plots_in_view_{name}"] = v["plots_in_view"]
        summary[f"stream_age_s_{name}"] = v["stream_age_s"]
    return summary


def _lines(args: Args, trials: int, rows: list[dict], views: dict[str, dict], summary: dict) -> list[str]:
    fps, scale = summary["stream_fps_configured"], summary["stream_scale"]
    options = "".join(f" --{k.replace('_', '-')} {v:g}" for k in ("stream_fps", "stream_scale")
                      if (v := getattr(args, k)) is not None)  # fmt: skip
    """Markdown lines: a row per trial, the click's stages, the operator view's layout per window."""
    lines = [
        "# bench.app: the operator app's latency, stream rate and CPU",
        "",
        f"Door {args.door} of the ambiguous cabinet, {trials} trials per row kind, this 2-core CPU. Stream",
        "clients receive all a browser receives and render nothing (a browser on another machine); the Chromium rows",
        "are a real browser (SwiftShader WebGL) on the same two cores as the server, clicking the handle on the camera",
        "image. CPU: the server process, % of one core, during the trial. Real time: robot seconds simulated per wall",
        f"second (the cell streams {fps:g} frames per robot second at {scale:g} of 640 x 480, so the stream rate is",
        f"at most {fps:g} times this).",
        f"Command: `.venv/bin/python -m bench.app{' --quick' if args.quick else ''}{options}`.",
        "",
        "| client | clients | opened | click to first estimate [s] | stream [fps] | real time | received per client"
        " [kB/s] | server CPU [%] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        latency = "-" if np.isnan(r["latency"]) else f"{r['latency']:.2f}"
        client = r["client"] if r["client"] != "chromium" else f"chromium {r['window']}"
        kb = "-" if np.isnan(r["kb_per_s"]) else f"{r['kb_per_s']:.0f}"
        lines.append(
            f"| {client} | {r['clients']} | {r['opened']} | {latency} | {r['fps']:.1f} | {r['real_time']:.2f} "
            f"| {kb} | {r['cpu']:.0f} |"
        )
    lines += [
        "",
        f"A browser click's stages (median over the browser trials): the server, from the click's arrival to the "
        f"first estimate sent, {1e3 * summary['click_server_s']:.0f} ms, of it the mask and grasp point "
        f"{1e3 * summary['click_segment_s']:.0f} ms, the visual prior (the flow network: scene cut, sampling, "
        f"inference) {1e3 * summary['click_prior_s']:.0f} ms -- {100 * summary['click_prior_share']:.0f} % of the "
        f"click-to-first-estimate latency ({summary['click_to_estimate_s']:.2f} s); the rest is the browser's: the "
        "click's way to the server and the estimate's to the page, in a Chromium rendering WebGL on the same CPU.",
    ]
    lines += [
        "",
        "The operator view during a browser trial, a few seconds into the pull (app.browser.view_layout): the share",
        "of the window the camera image covers, the share of the image another element covers (the page's own hit",
        "test on a 40 x 40 grid), whether the twist, force and theta plots are whole in the window without scrolling,",
        "and the stream's age the page showed.",
        "",
        "| window | camera view fraction | occluded fraction | plots in view | stream age [s] | screenshot |",
        "|---|---|---|---|---|---|",
    ]
    for name, v in views.items():
        age = "-" if v["stream_age_s"] is None else f"{v['stream_age_s']:.2f}"
        lines.append(f"| {name} | {v['camera_view_fraction']:.3f} | {v['camera_view_occluded_fraction']:.3f} | "
                     f"{v['plots_in_view']} | {age} | `{results_name(f'app_{name}', args.quick)}.png` |")  # fmt: skip
    lines += ["", "Summary: `" + json.dumps(summary) + "`", ""]
    return lines


if __name__ == "__main__":
    main(tyro.cli(Args))
