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


def wait_for_camera_view(app, client, size: tuple[int, int], timeout: float = 30.0) -> None:
    """Wait until ``client`` (a viser client of ``app``, an app.server.OperatorApp) reports the canvas of a window of
    ``size`` (width, height) -- the side panel docked beside it -- and shows the camera view fitted to it."""

    def fitted() -> bool:
        camera = client.camera
        if camera.image_height != size[1] or camera.image_width >= size[0] or not app.view.has_camera:
            return False
        _, _, _, fov = app.view.camera_view((camera.image_width, camera.image_height))
        return abs(camera.fov - fov) < 1e-6 and np.allclose(camera.position, app.view.T_world_camera[:3, 3])

    try:
        wait_until(fitted, timeout, f"the camera view to fit a {size[0]} x {size[1]} window")
    except TimeoutError as err:
        c = client.camera
        raise TimeoutError(f"{err}: the browser reports a {c.image_width} x {c.image_height} canvas, fov {c.fov:.4f} "
                           f"rad, camera at {np.round(c.position, 4)}; the app's view is "
                           f"{app.views.get(client.client_id)!r}") from err  # fmt: skip


_LAYOUT_JS = """([corners, samples]) => {
  const canvases = [...document.querySelectorAll('canvas')];
  const gl = canvases.reduce((a, c) => (c.width * c.height > (a ? a.width * a.height : -1) ? c : a), null);
  const r = gl.getBoundingClientRect();
  const W = window.innerWidth, H = window.innerHeight;
  // the image's screen rectangle, clipped to the 3-D canvas and the window
  const xs = corners.map(p => p[0]), ys = corners.map(p => p[1]);
  const x0 = Math.max(Math.min(...xs), r.left, 0), x1 = Math.min(Math.max(...xs), r.right, W);
  const y0 = Math.max(Math.min(...ys), r.top, 0), y1 = Math.min(Math.max(...ys), r.bottom, H);
  const area = Math.max(x1 - x0, 0) * Math.max(y1 - y0, 0);
  let covered = 0, total = 0;
  const covers = {};
  for (let i = 0; i < samples; i++) for (let j = 0; j < samples; j++) {
    if (area <= 0) break;
    const x = x0 + (i + 0.5) * (x1 - x0) / samples, y = y0 + (j + 0.5) * (y1 - y0) / samples;
    total += 1;
    const top = document.elementFromPoint(x, y);
    if (top !== gl) {
      covered += 1;
      const cls = top && typeof top.className === 'string' && top.className ? '.' + top.className.split(' ')[0] : '';
      const name = top ? top.tagName.toLowerCase() + cls : 'none';
      covers[name] = (covers[name] || 0) + 1;
    }
  }
  // the plots: each uPlot chart whole inside the window and on top at its centre and corners
  const plots = [...document.querySelectorAll('.uplot')].filter(p => p.offsetParent !== null).map(p => {
    const q = p.getBoundingClientRect();
    const inside = q.width > 0 && q.height > 0 && q.left >= 0 && q.top >= 0 && q.right <= W && q.bottom <= H;
    // (12 px in from the corners: a scroll bar may overlay the panel's edge)
    const points = [[q.left + q.width / 2, q.top + q.height / 2], [q.left + 12, q.top + 12],
                    [q.right - 12, q.bottom - 12]];
    const onTop = points.every(([x, y]) => p.contains(document.elementFromPoint(x, y)));
    const title = p.querySelector('.u-title');
    return {title: title ? title.textContent : '', inside: inside && onTop, rect: [q.left, q.top, q.width, q.height]};
  });
  return {viewport: [W, H], canvas: [r.left, r.top, r.width, r.height], image: [x0, y0, x1 - x0, y1 - y0],
          image_fraction: area / (W * H), occluded_fraction: total ? covered / total : 1, covers, plots,
          stream_age_s: window.ajarStreamAge === undefined ? null : window.ajarStreamAge};
}"""


def view_layout(page, view, camera, samples: int = 40) -> dict:
    """Where things are in a browser showing the app (``page``: Playwright's; ``view``: app.scene_view.SceneView;
    ``camera``: that browser's viser camera), measured in the page:

    - ``camera_view_fraction``: the share of the window the camera image covers (its corners projected through the
      browser's camera -- the projection a click on the image is tested with -- clipped to the 3-D canvas);
    - ``camera_view_occluded_fraction``: the share of ``samples`` x ``samples`` points over the image where another
      element is on top of the 3-D canvas (the page's own hit test);
    - ``plots``: each visible uPlot chart, whether it is whole in the window and on top; ``plots_in_view``: 1 when the
      twist, force and theta plots all are;
    - ``covers``: what covers it, element (tag.class) -> samples;
    - ``stream_age_s``: the stream's age the page shows (static/ajar.js), s.
    """
    w, h = view.image_size_px
    corners = [screen_point(view, camera, uv) for uv in ((0, 0), (w, 0), (w, h), (0, h))]
    out = page.evaluate(_LAYOUT_JS, [[list(map(float, c)) for c in corners], samples])
    titles = [p["title"] for p in out["plots"] if p["inside"]]
    wanted = ("ξ: v", "ξ: ω", "wrist force", "θ")
    out["camera_view_fraction"] = out.pop("image_fraction")
    out["camera_view_occluded_fraction"] = out.pop("occluded_fraction")
    out["plots_in_view"] = int(all(any(t.startswith(w_) for t in titles) for w_ in wanted))
    return out


DRAW_COUNTER_JS = """(() => {
  // every WebGL draw call and every animation frame of this page, counted (installed before the page's scripts)
  window.ajarDraws = 0; window.ajarFrames = 0;
  for (const C of [window.WebGLRenderingContext, window.WebGL2RenderingContext]) {
    if (!C) continue;
    for (const m of ["drawArrays", "drawElements", "drawArraysInstanced", "drawElementsInstanced"]) {
      const f = C.prototype[m];
      if (f) C.prototype[m] = function (...args) { window.ajarDraws++; return f.apply(this, args); };
    }
  }
  const tick = () => { window.ajarFrames++; requestAnimationFrame(tick); };
  requestAnimationFrame(tick);
})();"""
"""Add to a Playwright page (``page.add_init_script``) before it loads for ``draws_per_frame``."""


def draws_per_frame(page, seconds: float = 2.0, min_frames: int = 5, timeout: float = 60.0) -> tuple[float, float]:
    """(WebGL draw calls per frame, frames per second) of ``page`` over at least ``seconds`` and ``min_frames``
    frames (TimeoutError if it draws fewer in ``timeout`` [s]), counted by DRAW_COUNTER_JS (which the page must
    carry). What the 3-D view draws, as a count: the frame rate is the machine's."""
    read = "[window.ajarDraws, window.ajarFrames, performance.now()]"
    if page.evaluate("window.ajarDraws === undefined"):
        raise ValueError("the page has no draw counter: page.add_init_script(DRAW_COUNTER_JS) before page.goto")
    d0, f0, t0 = page.evaluate(read)
    page.wait_for_timeout(1000 * seconds)
    d1, f1, t1 = page.evaluate(read)
    while f1 - f0 < min_frames:
        if t1 - t0 > 1000 * timeout:
            raise TimeoutError(f"the page drew {f1 - f0} frames in {timeout} s (wanted {min_frames})")
        page.wait_for_timeout(200)
        d1, f1, t1 = page.evaluate(read)
    return (d1 - d0) / (f1 - f0), 1000 * (f1 - f0) / (t1 - t0)
