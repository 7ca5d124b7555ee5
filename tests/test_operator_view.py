"""The operator view without a browser: what is drawn on the camera image (app.overlay), the state banner's phases and
the plots' bounded, per-trial series (app.panels), the camera view's fit (app.scene_view), and the app's web assets
served beside viser's page (app.web) over a real server."""

from __future__ import annotations

import math
import urllib.error
import urllib.request

import numpy as np

from app.browser import free_port
from app.overlay import GRASP_RGB, MASK_RGB, PRISMATIC_RGB, ImageOverlay
from app.panels import Series, describe_phase
from app.scene_view import SceneView
from pipeline import screw
from pipeline.control.controller import Failure, StepRecord, TrialResult, TrialState
from pipeline.perception.prior import AffordancePrior
from pipeline.robot_interface import RGBDFrame, project
from sim.trial import TrialOutcome

W, H = 480, 360
K = np.array([[400.0, 0, 240], [0, 400, 180], [0, 0, 1]])


def _frame() -> RGBDFrame:
    """A camera at the world origin looking along world +z (its optical frame is the world's)."""
    return RGBDFrame(np.zeros((H, W, 3), np.uint8), np.ones((H, W), np.float32), K, np.eye(4))


def _prior(points: np.ndarray, std: np.ndarray) -> AffordancePrior:
    flow = np.tile([0.0, 0.01, 0.0], (len(points), 1))  # down the image
    return AffordancePrior(points, flow, std)


def _record(twist: np.ndarray, T_world_base: np.ndarray, joint_type: str = "prismatic") -> StepRecord:
    return StepRecord(time=1.0, state=TrialState.PULL, twist=twist, twist_std=np.full(6, 1e-3), joint_type=joint_type,
                      axis_direction_world=twist[:3], axis_point_world=T_world_base[:3, 3], theta=0.1, force=2.0,
                      force_factors=0, kinematic_measurements=5, solve_ms=1.0, T_world_base=T_world_base,
                      twist_covariance=np.eye(6) * 1e-6)  # fmt: skip


# ---------------------------------------------------------------------------------------------------- overlay
def test_the_overlay_draws_the_part_the_grasp_point_and_the_estimate_where_the_camera_sees_them():
    frame = _frame()
    overlay = ImageOverlay()
    blank = np.zeros((H, W, 3), np.uint8)
    assert overlay.draw(blank) is blank  # nothing drawn before a click

    # the clicked part: a square of the click frame (640 x 480; the stream is 0.75 of it) around pixel (320, 240)
    mask = np.zeros((480, 640), bool)
    mask[200:280, 280:360] = True
    grasp = np.array([0.1, 0.05, 1.0])  # projects to (280, 200) in the stream frame
    points = np.array([[0.0, 0.0, 1.0], [0.02, 0.0, 1.0]])
    overlay.set_click(frame, 0.75, mask, grasp, _prior(points, np.array([[1e-3] * 3, [5e-2] * 3])))
    image = overlay.draw(blank)
    assert image is not blank and not blank.any()  # drawn on a copy
    u, v = project(frame, grasp[None])[0].round().astype(int)
    assert (u, v) == (280, 200) and tuple(image[v, u]) == GRASP_RGB
    # the outline: the mask's border scaled to the stream frame, (210..270) x (150..210)
    assert tuple(image[150, 240]) == MASK_RGB and tuple(image[180, 210]) == MASK_RGB
    assert not image[165, 225].any()  # the part's inside is left clear
    # the flow arrows, 5 cm down from each point (20 px): the certain point's green, the unsure one's red
    assert image[185:195, 239:242, 1].max() > 150 and image[185:195, 239:242, 0].max() < 80
    assert image[185:195, 247:250, 0].max() > 150 and image[185:195, 247:250, 1].max() < 100

    # a slide along world +x from the grasp point: a green line to the right of it
    T_world_base = np.eye(4)
    T_world_base[:3, 3] = grasp
    overlay.set_estimate(frame, _record(np.array([1.0, 0, 0, 0, 0, 0]), T_world_base))
    image = overlay.draw(blank)
    row = image[200, 290:400]
    assert (np.abs(row.astype(int) - PRISMATIC_RGB).sum(axis=1) < 60).sum() > 50
    assert not image[260:300, 20:200].any()  # nothing drawn far from the part and the line

    overlay.clear()
    assert overlay.draw(blank) is blank


def test_a_segment_behind_the_camera_is_not_drawn():
    frame = _frame()
    overlay = ImageOverlay()
    mask = np.zeros((480, 640), bool)
    mask[10:20, 10:20] = True
    overlay.set_click(frame, 0.75, mask, np.array([0.0, 0.0, 1.0]), _prior(np.array([[0.0, 0, 1.0]]), np.ones((1, 3))))
    T_world_base = np.eye(4)
    T_world_base[:3, 3] = (0.0, 0.0, 0.2)
    overlay.set_estimate(frame, _record(np.array([0.0, 0, -1.0, 0, 0, 0]), T_world_base))  # toward and past the eye
    assert overlay.draw(np.zeros((H, W, 3), np.uint8)).any()  # the rest is drawn; no error, no garbage line
    assert overlay._drawing.axis is None


# ---------------------------------------------------------------------------------------------------- banner, plots
def test_the_banner_says_each_phase_and_a_blocked_pull_teaches_a_force_factor():
    slide = _record(np.array([1.0, 0, 0, 0, 0, 0]), np.eye(4))
    assert describe_phase("idle").tone == "idle" and "Click a handle" in describe_phase("idle").line
    assert describe_phase("pull", slide).label == "pulling" and "a slide" in describe_phase("pull", slide).line
    blocked = describe_phase("pull", slide, since_force_factor=1.0)
    assert blocked.label == "blocked → force factor" and blocked.tone == "learning" and "slide" in blocked.line
    assert describe_phase("pull", slide, since_force_factor=10.0).label == "pulling"
    assert describe_phase("regrasp").label == "slip → re-grasp"
    assert describe_phase("stopped").tone == "failed"
    result = TrialResult(TrialState.FAILED, "IK infeasible", Failure.IK_INFEASIBLE, None, [], 0, 0.0, 3.0, None, None)
    failed = TrialOutcome("cabinet", "top left", 0, 0, result, 0.2, 0.2, "revolute", False, float("nan"))
    phase = describe_phase("idle", summary=failed)
    assert phase.label == "failed" and "IK infeasible" in phase.line and "20 %" in phase.line
    kiosk = describe_phase("pull", slide, since_force_factor=1.0, door="Door 4 of 4, bottom right, sliding")
    assert kiosk.line.startswith("Door 4 of 4, bottom right, sliding: The part did not move that way")


def test_the_plots_keep_one_trial_and_the_force_stops_growing_when_it_ends():
    series = Series()
    series.add_force(0.0, 1.0)
    assert len(series.arrays()[4]) == 0  # no trial yet: nothing kept
    series.start(10.0)
    for k in range(5):
        series.add_force(10.0 + k, float(k))
    assert list(series.arrays()[4]) == [0, 1, 2, 3, 4]  # on the trial's clock
    series.end()
    series.add_force(20.0, 5.0)
    assert len(series.arrays()[5]) == 5  # the ended trial's plot stays as it was
    series.start(30.0)
    assert len(series.arrays()[5]) == 0  # the next trial starts afresh


# ---------------------------------------------------------------------------------------------------- camera view
def test_the_camera_view_fits_the_whole_image_in_any_canvas():
    view = SceneView.__new__(SceneView)  # only the geometry: no server
    view.T_world_camera = screw.exp(np.array([0.1, -0.2, 0.3, 0.2, 0.1, -0.4]), 1.0)
    view.intrinsics_stream, view.stream_size_px = K, (W, H)
    for canvas in ((600, 1000), (1000, 1000), (1016, 850), (1536, 1080), (2500, 1000)):
        position, look_at, up, fov = view.camera_view(canvas, margin_px=12)
        assert np.allclose(position, view.T_world_camera[:3, 3])
        assert np.allclose(look_at - position, view.T_world_camera[:3, 2])
        assert np.allclose(up, -view.T_world_camera[:3, 1])
        f = 0.5 * canvas[1] / math.tan(fov / 2)  # the browser's focal length [px]
        image_w, image_h = f * W / K[0, 0], f * H / K[1, 1]  # the image's size on the canvas [px]
        assert image_h <= canvas[1] + 1e-6 and image_w <= canvas[0] - 24 + 1e-6  # whole, clear of the margins
        assert abs(image_h - canvas[1]) < 1e-6 or abs(image_w - (canvas[0] - 24)) < 1e-6  # as large as it fits


# ---------------------------------------------------------------------------------------------------- web assets
def test_the_app_serves_its_assets_and_links_them_into_viser_page():
    from app.origin import OriginGuard

    server = OriginGuard("127.0.0.1").serve(free_port(), verbose=False)
    base = f"http://127.0.0.1:{server.get_port()}"
    try:
        page = urllib.request.urlopen(base + "/").read().decode()
        for tag in ('href="/ajar/ajar.css"', 'src="/ajar/ajar.js"', 'href="/ajar/ajar.svg"'):
            assert tag in page
        assert '<div id="root"></div>' in page  # still viser's page
        reply = urllib.request.urlopen(base + "/ajar/ajar.css")
        assert reply.headers["Content-Type"].startswith("text/css") and b".ajar-banner" in reply.read()
        assert b"ajarStreamAge" in urllib.request.urlopen(base + "/ajar/ajar.js").read()
        assert urllib.request.urlopen(base + "/ajar/ajar.svg").read().startswith(b"<svg")
        assert abs(float(urllib.request.urlopen(base + "/ajar/time").read()) - __import__("time").time()) < 5
        for bad in ("/ajar/nothing.css", "/ajar/../pyproject.toml", "/ajar/%2e%2e/app/web.py"):
            try:
                urllib.request.urlopen(base + bad)
                raise AssertionError(f"{bad} was served")
            except urllib.error.HTTPError as err:
                assert err.code == 404
    finally:
        server.stop()


def test_the_force_plots_threshold_is_held_from_each_estimate_to_the_next():
    from app.panels import _held

    t, values = np.array([1.0, 2.0, 3.0]), np.array([8.0, np.nan, 12.0])
    np.testing.assert_array_equal(_held(t, values, np.array([0.5, 1.0, 2.5, 3.5]), 60.0), [8.0, 8.0, 8.0, 12.0])
    np.testing.assert_array_equal(_held(t[:0], values[:0], np.array([0.0, 1.0]), 60.0), [60.0, 60.0])
