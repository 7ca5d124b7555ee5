"""The operator view in a real browser (Debian's Chromium through Playwright): the camera image fills the view beside
the panel with nothing over it, a click on it selects the pixel under the mouse whatever the window's size, the view
toggles between the robot's camera and the free 3-D view (button and key), and the page carries the app's own assets
(its stylesheet applied, the stream's age shown). The plots during a trial are checked in test_browser.py's trial."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from app.browser import free_port, wait_for_camera_view, wait_until

pytestmark = [pytest.mark.slow, pytest.mark.browser]


@pytest.fixture(scope="module")
def app():
    from app.browser import CHROMIUM

    if not Path(CHROMIUM).exists() or shutil.which("chromium") is None:
        pytest.fail("Debian's chromium is missing: bash scripts/setup.sh installs it (or deselect: -m 'not browser')")
    from app.origin import OriginGuard
    from app.server import OperatorApp
    from sim.cell import CellConfig

    server = OriginGuard("127.0.0.1").serve(free_port(), verbose=False)
    app = OperatorApp(server, CellConfig(runs_dir=None))
    assert app.cell.wait_idle(60)
    yield app
    app.shutdown()
    server.stop()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    from app.browser import launch_chromium

    with sync_playwright() as pw:
        browser = launch_chromium(pw)
        yield browser
        browser.close()


def _open(app, browser, size: tuple[int, int]):
    """(page, its viser client) of a new operator page of ``size`` (width, height), in the camera view, counting its
    WebGL draw calls (app.browser.draws_per_frame)."""
    from app.browser import DRAW_COUNTER_JS

    before = set(app.server.get_clients())
    page = browser.new_page(viewport={"width": size[0], "height": size[1]})
    page.add_init_script(DRAW_COUNTER_JS)
    page.goto(app.operators.url())
    wait_until(lambda: set(app.server.get_clients()) - before, 30, "the page to connect")
    (client_id,) = set(app.server.get_clients()) - before
    client = app.server.get_clients()[client_id]
    wait_until(lambda: client.camera.image_height > 0 and app.view.has_camera, 30, "the page's camera")
    page.locator("#ajar-banner").wait_for(timeout=30_000)
    wait_for_camera_view(app, client, size)
    return page, client


def _handle_pixel(app, door: int) -> tuple[float, float]:
    from sim.segmentation import click_pixel
    from sim.trial import emulated_click

    uv = click_pixel(app.depth_frame, emulated_click(app.cell.world, door, np.random.default_rng(0)))
    return uv[0] / app.snapshot.scale, uv[1] / app.snapshot.scale


@pytest.mark.parametrize("size", [(1100, 900), (1400, 850), (1920, 1080)])
def test_the_camera_image_fills_the_view_uncovered_and_a_click_selects_the_pixel_under_the_mouse(app, browser, size):
    from app.browser import screen_point, view_layout

    page, client = _open(app, browser, size)
    try:
        page.wait_for_timeout(9500)  # viser's software-WebGL warning closes itself (static/ajar.js)
        layout = view_layout(page, app.view, client.camera)
        assert layout["camera_view_fraction"] >= 0.3, layout
        assert layout["camera_view_occluded_fraction"] <= 0.02, layout
        canvas = layout["canvas"]
        assert canvas[0] + canvas[2] <= size[0] - 300  # the panel is beside the view, not over it

        clicked, arrived = [], []
        real = app.click_pixel
        app.click_pixel = lambda uv, clicked_at=None, client=None: clicked.append(uv)
        # every scene click the browser sends, beside the app's own handler: a lost click says where it was lost
        arrival = app.server.scene.on_click()(lambda event: arrived.append(
            (event.client_id, app.operators.operator, app.pixel_of_ray(np.asarray(event.ray_origin),
                                                             np.asarray(event.ray_direction)))))  # fmt: skip
        try:
            for door in (0, 3):
                target = _handle_pixel(app, door)
                count = len(clicked)  # (before the click: it may reach the app before the next line)
                page.mouse.click(*screen_point(app.view, client.camera, target))
                try:
                    wait_until(lambda n=count: len(clicked) > n, 30, "the click to reach the app")
                except TimeoutError as err:
                    raise AssertionError(f"client {client.client_id}, clicks the server saw (client, operator, "
                                         f"pixel): {arrived}") from err  # fmt: skip
                page.wait_for_timeout(400)  # (the debounce)
                assert np.linalg.norm(np.subtract(clicked[-1], target)) < 1.5, (door, clicked[-1], target)
        finally:
            app.click_pixel = real
            app.server.scene.remove_click_callback(arrival)
    finally:
        page.close()


def test_the_view_toggles_to_the_free_3d_view_and_back_and_a_resize_refits_the_camera(app, browser):
    from app.browser import draws_per_frame

    page, client = _open(app, browser, (1400, 850))
    try:
        # the camera view draws the image and what is drawn in front of it, not the scene the image hides (robot,
        # cabinet, cloud, floor: culled by its far plane), which made every frame cost Chromium here 0.25 s
        camera_draws, _ = draws_per_frame(page)
        assert camera_draws <= 12, camera_draws
        page.get_by_role("button", name="3-D").click()
        free, _ = app.view.default_view()
        wait_until(lambda: np.allclose(client.camera.position, free, atol=1e-6), 10, "the free 3-D view")
        assert app.views[client.client_id] == "3-D"
        page.wait_for_timeout(500)
        free_draws, _ = draws_per_frame(page)
        assert free_draws >= 20, free_draws  # the robot's links, the cabinet's parts, the cloud, the floor
        page.mouse.click(300, 400)  # focus the 3-D view, then the key
        page.keyboard.press("c")
        wait_until(lambda: app.views[client.client_id] == "Camera", 10, "the key to switch back")
        wait_for_camera_view(app, client, (1400, 850))
        page.set_viewport_size({"width": 1700, "height": 800})
        wait_for_camera_view(app, client, (1700, 800))  # the new canvas shape: the field of view refitted
        assert client.camera.image_width > 1016
    finally:
        page.close()


def test_the_page_carries_the_apps_stylesheet_and_shows_the_streams_age(app, browser):
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    page, _ = _open(app, browser, (1400, 850))
    try:
        colour = page.evaluate("getComputedStyle(document.getElementById('ajar-banner')).backgroundColor")
        assert colour == "rgb(92, 99, 112)", colour  # .ajar-idle in static/ajar.css
        assert page.evaluate("[...document.styleSheets].some(s => (s.href || '').endsWith('/ajar/ajar.css'))")
        # ajar.js pinned the 3-D view's resolution to the screen's before viser read the address (headless: 1)
        assert page.evaluate("new URLSearchParams(location.search).get('fixedDpr')") == "1"
        page.wait_for_function("document.getElementById('ajar-age').textContent.startsWith('stream age')",
                               timeout=15_000)  # fmt: skip
        # this machine's stream, both clocks the same: fresh to a few frames (a page just opened may start behind)
        try:
            page.wait_for_function("window.ajarStreamAge > -0.5 && window.ajarStreamAge < 1.0", timeout=10_000)
        except PlaywrightTimeout:
            pytest.fail(f"the stream's age stayed {page.evaluate('window.ajarStreamAge')} s (wanted -0.5 to 1)")
    finally:
        page.close()
