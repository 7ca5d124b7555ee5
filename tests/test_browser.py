"""A real browser on the operator app: Debian's Chromium (driven by Playwright) opens the page, the operator clicks a
door's handle on the camera image, the door opens in the simulation and the page shows the estimate; a second
browser watches, has its click refused, and disconnects mid-trial without disturbing it. Saves screenshots to
tests/artifacts/ (not committed)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from app.browser import free_port, wait_until

ARTIFACTS = Path(__file__).parent / "artifacts"

pytestmark = [pytest.mark.slow, pytest.mark.browser]


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    from app.browser import CHROMIUM

    if not Path(CHROMIUM).exists() or shutil.which("chromium") is None:
        pytest.fail("Debian's chromium is missing: bash scripts/setup.sh installs it (or deselect: -m 'not browser')")
    from app.origin import OriginGuard
    from app.server import OperatorApp
    from sim.cell import CellConfig

    server = OriginGuard("127.0.0.1").serve(free_port(), verbose=False)
    app = OperatorApp(server, CellConfig(runs_dir=tmp_path_factory.mktemp("runs")))
    assert app.cell.wait_idle(60)
    yield app
    app.shutdown()
    server.stop()


def test_a_click_on_the_handle_in_the_browser_opens_the_door_and_the_page_shows_the_estimate(app):
    from playwright.sync_api import sync_playwright

    from app.browser import VIEWPORT, launch_chromium, screen_point, view_layout
    from sim.segmentation import click_pixel
    from sim.trial import emulated_click

    ARTIFACTS.mkdir(exist_ok=True)
    door = 3
    with sync_playwright() as pw:
        browser = launch_chromium(pw)
        watcher = browser.new_page(viewport=VIEWPORT)  # the first to connect, without the token: it only watches
        watcher.goto(f"http://127.0.0.1:{app.server.get_port()}")
        wait_until(lambda: len(app.server.get_clients()) == 1, 30, "the watcher's browser to connect")
        watcher_client = next(iter(app.server.get_clients().values()))
        operator = browser.new_page(viewport=VIEWPORT)
        operator.goto(app.operators.url())
        wait_until(lambda: len(app.server.get_clients()) == 2, 30, "the operator's browser to connect")
        operator_client = next(c for i, c in app.server.get_clients().items() if i != watcher_client.client_id)
        # (viser lists a client before the app's connect callback has run: under load, later)
        wait_until(
            lambda: app.operators.operator == operator_client.client_id, 30, "the operator's browser to be granted"
        )
        assert not app.operators.has_token(watcher_client)
        # a watcher's Take control is refused: it has no token
        watcher.get_by_role("tab", name="Scene").click()  # (the tab with the scene's controls)
        watcher.get_by_role("button", name="Take control").click()
        watcher.wait_for_timeout(1000)
        assert app.operators.operator == operator_client.client_id
        operator.locator("#ajar-status").wait_for(timeout=30_000)
        wait_until(lambda: operator_client.camera.image_height > 0 and app.snapshot is not None, 30, "the first frame")
        operator.wait_for_timeout(3000)  # the image texture reaches the page

        # where the camera sees the door's handle, and where that pixel is on each browser's screen
        world = app.cell.world
        handle_uv = click_pixel(app.depth_frame, emulated_click(world, door, np.random.default_rng(0)))
        handle_uv = (handle_uv[0] / app.snapshot.scale, handle_uv[1] / app.snapshot.scale)

        # the watcher's click is refused: no trial starts
        watcher.mouse.click(*screen_point(app.view, watcher_client.camera, handle_uv))
        watcher.wait_for_timeout(1500)
        assert app.cell.state == "idle" and app.cell.last_outcome is None

        # the operator's click starts the trial on that door
        operator.mouse.click(*screen_point(app.view, operator_client.camera, handle_uv))
        wait_until(lambda: app.cell.busy, 10, "the click to start a trial")
        wait_until(lambda: app.cell.state == "pull", 30, "the pull to start")
        watcher.close()  # a watcher leaves mid-trial
        operator.wait_for_timeout(3000)
        operator.screenshot(path=str(ARTIFACTS / "browser_mid_trial.png"))
        # during the trial the plots are in view without scrolling, the camera image is large and nothing covers it
        layout = view_layout(operator, app.view, operator_client.camera)
        assert layout["plots_in_view"] == 1, layout["plots"]
        assert layout["camera_view_fraction"] >= 0.3 and layout["camera_view_occluded_fraction"] <= 0.02, layout
        assert operator.locator("#ajar-phase").inner_text().lower() in ("pulling", "blocked → force factor")
        wait_until(lambda: app.cell.last_outcome is not None, 180, "the trial to end")
        summary = app.cell.last_outcome
        assert summary.part_index == door
        assert summary.success, f"opened {summary.opened_fraction:.2f}: {summary.result.reason}"

        # the page shows the estimate and the outcome
        operator.wait_for_function(
            "document.querySelector('#ajar-outcome') && "
            "document.querySelector('#ajar-outcome').textContent.includes('succeeded')",
            timeout=20_000,
        )
        assert operator.locator("#ajar-joint").inner_text() == "prismatic"
        assert operator.locator("#ajar-phase").inner_text().lower() == "done"
        force_samples = len(app.panels.force_plot.data[0])
        operator.wait_for_timeout(2000)
        assert len(app.panels.force_plot.data[0]) == force_samples  # the ended trial's force plot stops growing
        assert "kinematic" in operator.locator("#ajar-factors").inner_text()
        operator.screenshot(path=str(ARTIFACTS / "browser_after_trial.png"))
        browser.close()
    assert app.gate.rejected == 0, app.gate.last_rejection  # all a real page sent passed the gate (app.gate)

    # the trial was recorded: the panel lists it, and its estimates replay
    wait_until(lambda: "succeeded" in app.panels.episodes.content, 10, "the episode list to show the trial")
    (path,) = app.panels.episode_paths.values()
    assert "all reproduced" in app.replay_episode(path)
    assert "all reproduced" in app.panels.replay_result.content


def test_a_click_on_the_point_cloud_selects_the_pixel_it_shows(app):
    """The other way to click: a ray through the 3-D view that misses the camera image but hits the point cloud
    selects the pixel of the cloud point it hits, and the session takes it as a click on that door."""
    from pipeline.robot_interface import project

    door = 1
    app.cell.reset().result(timeout=60)
    wait_until(lambda: app.cell.state == "idle" and app.depth_frame is not None and len(app.view.cloud_world) > 0,
          60, "the point cloud")  # fmt: skip
    handle = app.cell.world.handle_world(door)
    cloud = app.view.cloud_world
    target = cloud[np.argmin(np.linalg.norm(cloud - handle, axis=1))].astype(np.float64)
    origin = target + np.array([-1.0, -0.2, 0.6])  # from behind the robot, away from the camera image
    uv = app.pixel_of_ray(origin, target - origin)
    assert uv is not None
    expected = project(app.depth_frame, target[None])[0] / app.snapshot.scale
    assert np.linalg.norm(np.asarray(uv) - expected) < 1.0
    accepted = app.click_pixel(uv).result(timeout=30)
    assert accepted.part_index == door
    app.cell.stop()
    assert app.cell.wait_idle(60)


def test_the_space_bar_stops_the_arm_from_a_watching_browser(app):
    """Stop is on a key in every browser, the watchers' too (viser's command hotkey: a path no role check refuses)."""
    from playwright.sync_api import sync_playwright

    from app.browser import VIEWPORT, launch_chromium

    stops = []
    real_stop = app.cell.stop
    app.cell.stop = lambda: stops.append(1) or real_stop()
    try:
        with sync_playwright() as pw:
            browser = launch_chromium(pw)
            watcher = browser.new_page(viewport=VIEWPORT)
            watcher.goto(f"http://127.0.0.1:{app.server.get_port()}")
            watcher.locator("#ajar-status").wait_for(timeout=30_000)
            watcher.wait_for_timeout(1000)
            watcher.mouse.click(VIEWPORT["width"] // 3, VIEWPORT["height"] // 2)  # focus the page, not an input
            watcher.keyboard.press("Space")
            wait_until(lambda: stops == [1], 10, "the space bar's Stop to reach the session")
            browser.close()
    finally:
        app.cell.stop = real_stop
    assert app.cell.state in ("stopped", "idle")
    app.cell.reset().result(timeout=60)
