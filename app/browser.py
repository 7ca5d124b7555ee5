"""Driving the operator app from a real browser, for the browser tests and bench.app: Debian's Chromium through
Playwright (``playwright install`` cannot download browsers here), and where on a browser's screen a camera pixel
shows, so a scripted mouse click lands on a given handle of the camera image."""

from __future__ import annotations

import socket
import time

import numpy as np
import viser.transforms as vtf

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--no-first-run",
)  # fmt: skip
VIEWPORT = {"width": 1400, "height": 850}


def free_port() -> int:
    """A TCP port on 127.0.0.1 nothing listens on now (for a server started by a test or benchmark)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(condition, timeout: float, what: str) -> None:
    """Poll ``condition()`` every 10 ms; TimeoutError naming ``what`` after ``timeout`` [s]."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.01)


def launch_chromium(playwright):
    """A headless Chromium (WebGL on SwiftShader) from a ``sync_playwright()`` context."""
    return playwright.chromium.launch(executable_path=CHROMIUM, headless=True, args=list(CHROMIUM_ARGS))


def screen_point(view, camera, uv: tuple[float, float]) -> tuple[float, float]:
    """Where pixel ``uv`` of the camera image (full-resolution pixels) shows on a browser's screen [CSS px]: the
    image node's point (``view``: app.scene_view.SceneView) projected through the browser's own camera
    (``camera``: a viser client's camera -- position, orientation, vertical fov and canvas size as it reports)."""
    x = (uv[0] / view.image_size_px[0] - 0.5) * view.image_size_m[0]
    y = (uv[1] / view.image_size_px[1] - 0.5) * view.image_size_m[1]
    p_world = (view.T_world_image @ np.array([x, y, 0.0, 1.0]))[:3]
    p_camera = vtf.SO3(camera.wxyz).as_matrix().T @ (p_world - camera.position)  # OpenCV camera frame
    if p_camera[2] <= 0:
        raise ValueError(f"pixel {uv} of the camera image is behind the browser's camera")
    f = 0.5 * camera.image_height / np.tan(0.5 * camera.fov)
    x_screen = 0.5 * camera.image_width + f * p_camera[0] / p_camera[2]
    return x_screen, 0.5 * camera.image_height + f * p_camera[1] / p_camera[2]


def foreign_page_result(browser, port: int) -> str:
    """A page served from another origin (a local HTTP server on another port) tries the app's websocket on
    ``port`` in ``browser`` (a Playwright browser): "refused" or "open"."""
    import threading
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    import viser

    html = (f'<script>window.result="pending";const ws=new WebSocket("ws://127.0.0.1:{port}/","viser-v'
            f'{viser.__version__}");ws.onopen=()=>{{window.result="open"}};ws.onerror=()=>{{if(window.result==='
            f'"pending")window.result="refused"}};</script>').encode()  # fmt: skip

    class Foreign(BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 -- http.server's name
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.end_headers()
            self.wfile.write(html)

        def log_message(self, *args):
            pass

    foreign = ThreadingHTTPServer(("127.0.0.1", free_port()), Foreign)
    threading.Thread(target=foreign.serve_forever, daemon=True).start()
    try:
        page = browser.new_page()
        page.goto(f"http://127.0.0.1:{foreign.server_address[1]}/")
        page.wait_for_function("window.result !== 'pending'", timeout=15000)
        result = page.evaluate("window.result")
        page.close()
        return result
    finally:
        foreign.shutdown()
