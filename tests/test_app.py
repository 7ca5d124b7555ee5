"""The operator app without a browser: click geometry, the cell's commands (bad clicks, busy, stop, close), and the
headless scripted-click path that opens each cabinet door (slow)."""

from __future__ import annotations

import json
import time
from dataclasses import replace

import numpy as np
import pytest

from app.browser import free_port
from app.scene_view import axis_lines, image_click_to_pixel, nearest_point_on_ray, uncertainty_colours
from app.server import Args, run_headless
from pipeline import screw
from pipeline.control.controller import ControllerConfig, Failure, StepRecord, TrialState
from pipeline.control.mobile_base import mobile_iiwa_urdf
from pipeline.perception.click import ClickConfig
from pipeline.perception.segment import SegmentationError
from sim.cell import BusyError, Cell, CellConfig, SceneChoice


# ---------------------------------------------------------------------------------------------------- geometry
def test_a_ray_through_an_image_pixel_maps_back_to_that_pixel():
    rng = np.random.default_rng(0)
    T_world_image = screw.exp(rng.normal(size=6), 1.0)
    size_m, size_px = (0.8, 0.6), (640, 480)
    for u, v in [(0.5, 0.5), (320, 240), (600.2, 13.7), (12.0, 470.0)]:
        x, y = (u / 640 - 0.5) * 0.8, (v / 480 - 0.5) * 0.6
        target = T_world_image @ np.array([x, y, 0.0, 1.0])
        origin = target[:3] + T_world_image[:3, :3] @ np.array([0.1, -0.2, -1.5])
        uv = image_click_to_pixel(origin, target[:3] - origin, T_world_image, size_m, size_px)
        assert uv is not None and np.allclose(uv, (u, v), atol=1e-6)
    # a ray beside the image, and one pointing away from it, select nothing
    centre = T_world_image[:3, 3]
    normal = T_world_image[:3, 2]
    beside = centre + T_world_image[:3, 0] * 0.5  # 0.5 m right of the centre: off a 0.8 m wide image
    assert image_click_to_pixel(beside - normal, normal, T_world_image, size_m, size_px) is None
    assert image_click_to_pixel(centre - normal, -normal, T_world_image, size_m, size_px) is None


def test_a_ray_selects_the_first_cloud_point_along_it():
    cloud = np.array([[0.0, 0.0, 2.0], [0.0, 0.005, 1.0], [0.5, 0.0, 0.5]])
    point = nearest_point_on_ray(cloud, np.zeros(3), np.array([0.0, 0.0, 1.0]))
    assert np.allclose(point, cloud[1])  # the nearer of the two on the ray; the third is off it
    assert nearest_point_on_ray(cloud, np.zeros(3), np.array([0.0, 1.0, 0.0])) is None


def test_uncertainty_colours_go_from_green_to_red():
    colours = uncertainty_colours(np.array([[0.01, 0.01, 0.01], [0.05, 0.05, 0.05]]))
    assert colours[0, 1] > colours[0, 0] and colours[1, 0] > colours[1, 1]


def _record(joint_type: str, twist: np.ndarray, covariance: np.ndarray) -> StepRecord:
    return StepRecord(
        time=0.0, state=TrialState.PULL, twist=twist, twist_std=np.sqrt(np.diag(covariance)), joint_type=joint_type,
        axis_direction_world=np.zeros(3), axis_point_world=np.zeros(3), theta=0.0, force=0.0, force_factors=0,
        kinematic_measurements=0, solve_ms=0.0, T_world_base=np.eye(4), twist_covariance=covariance,
    )  # fmt: skip


def test_the_drawn_axis_is_the_estimated_hinge_and_its_spread_grows_with_the_covariance():
    # a hinge along world z through (0, -0.3, 0), seen from a grasp frame at the origin
    twist = screw.twist_from_joint("revolute", np.array([0.0, 0.0, 1.0]), np.array([0.0, -0.3, 0.0]))
    tight, loose = np.eye(6) * 1e-6, np.eye(6) * 1e-2
    mean, spread = axis_lines(_record("revolute", twist, tight), length=0.6)
    assert mean.shape == (1, 2, 3) and spread.shape == (6, 2, 3)
    direction = mean[0, 1] - mean[0, 0]
    assert np.allclose(direction / np.linalg.norm(direction), [0, 0, 1], atol=1e-6)
    assert np.allclose(mean[0].mean(axis=0), [0, -0.3, 0], atol=1e-6)  # centred nearest the grasp point
    width_tight = np.abs(axis_lines(_record("revolute", twist, tight), 0.6)[1] - mean).max()
    width_loose = np.abs(axis_lines(_record("revolute", twist, loose), 0.6)[1] - mean).max()
    assert width_tight < 0.01 < width_loose
    # prismatic: an arrow from the grasp point along the direction
    mean, _ = axis_lines(_record("prismatic", np.array([1.0, 0, 0, 0, 0, 0]), tight), length=0.6)
    assert np.allclose(mean[0], [[0, 0, 0], [0.3, 0, 0]], atol=1e-6)


def test_the_light_robot_update_poses_the_joints_as_viser_urdf_does():
    from app.origin import OriginGuard
    from app.scene_view import RobotView

    server = OriginGuard("127.0.0.1").serve(free_port(), verbose=False)
    try:
        arm = np.array([0.3, -0.5, 1.1, -1.4, 0.7, 1.2, -2.0])
        base = np.array([0.4, -0.3, 0.8, 0.65])  # the mobile robot's x, y, yaw, lift: prismatic joints move frames
        for urdf, q in ((None, arm), (mobile_iiwa_urdf(), np.r_[base, arm])):
            robot = RobotView(server, urdf)
            robot.update(q)
            ours = [(f.wxyz.copy(), f.position.copy()) for f in robot.urdf._joint_frames]
            robot.urdf.update_cfg(q)
            for (wxyz, position), frame in zip(ours, robot.urdf._joint_frames, strict=True):
                assert np.allclose(position, frame.position, atol=1e-9)
                assert min(np.abs(wxyz - frame.wxyz).max(), np.abs(wxyz + frame.wxyz).max()) < 1e-6
    finally:
        server.stop()


# ---------------------------------------------------------------------------------------------------- cell
@pytest.fixture(scope="module")
def cell():
    with Cell(CellConfig(real_time=False)) as s:
        assert s.wait_idle(60)
        yield s


@pytest.mark.slow
def test_bad_clicks_are_refused_and_the_cell_keeps_serving(cell):
    for uv, words in [
        ((float("nan"), 10.0), "finite"),
        (("left", 3), "not a pixel"),
        ((-5.0, 10.0), "outside"),
        ((5000.0, 10.0), "outside"),
        ((20.0, 20.0), "depth"),  # the sky above the cabinet: nothing hit
    ]:
        future = cell.click(*uv)
        with pytest.raises(SegmentationError, match=words):
            future.result(timeout=30)
    assert cell.wait_idle(30) and cell.state == "idle"
    # and it still opens a door afterwards: the scripted click of the sliding door
    summary = cell.run_click(handle=3)
    assert summary.success, summary.result.reason


@pytest.mark.slow
def test_stop_halts_the_arm_where_it_is_and_a_click_meanwhile_is_refused(cell):
    cell.reset(SceneChoice("cabinet", 0, 2)).result(timeout=60)
    cell.click_handle(2).result(timeout=30)
    deadline = time.monotonic() + 60
    while cell.state != "pull" and time.monotonic() < deadline:
        time.sleep(0.01)
    assert cell.state == "pull"
    with pytest.raises(BusyError):
        cell.click(300.0, 300.0).result(timeout=5)
    time.sleep(0.5)
    assert cell.stop()
    assert cell.wait_idle(30)
    summary = cell.last_outcome
    assert summary.result.failure is Failure.STOPPED
    world = cell.world
    assert world.grasping, "a stopped arm keeps its grasp"
    q_before, part_before = world.robot.get_qpos().copy(), world.part_joint_positions()
    time.sleep(0.5)  # the cell keeps stepping the held arm meanwhile
    assert np.abs(world.robot.get_qpos() - q_before).max() < 2e-3
    assert np.abs(world.part_joint_positions() - part_before).max() < 2e-3
    cell.reset().result(timeout=60)


def _wait_state(cell, state: str, seconds: float = 60.0) -> None:
    deadline = time.monotonic() + seconds
    while cell.state != state and time.monotonic() < deadline:
        time.sleep(0.002)
    assert cell.state == state


def _held(world, seconds: float = 0.5, settle: float = 0.5) -> float:
    """[rad] how far the arm moved over ``seconds`` of the cell stepping it, after ``settle`` seconds to come to
    rest (an idle unpaced cell steps at about real time: a stopped arm is still braking right after the Stop)."""
    time.sleep(settle)
    q_before = world.robot.get_qpos().copy()
    time.sleep(seconds)
    return float(np.abs(world.robot.get_qpos() - q_before).max())


@pytest.mark.slow
def test_stop_during_segmentation_and_park_holds_the_arm_and_cancels_what_is_queued(cell):
    from sim.cell import StoppedError

    cell.reset(SceneChoice("cabinet", 0, 2)).result(timeout=60)
    assert cell.wait_idle(60)
    trials = cell._trials
    # during the click's segmentation (and prior inference): no trial starts, the parked arm stays
    future = cell.click_handle(2)
    _wait_state(cell, "segmenting")
    queued = cell.reset()  # queued behind the click
    assert cell.stop()
    with pytest.raises(StoppedError, match="segmented"):
        future.result(timeout=30)
    with pytest.raises(StoppedError, match="cancelled"):
        queued.result(timeout=5)
    assert cell.wait_idle(30) and cell.state == "stopped" and cell._trials == trials
    assert _held(cell.world) < 2e-3
    # during the park after a trial: the arm halts where it is, short of its parked posture, and holds
    cell.click_handle(2).result(timeout=30)
    _wait_state(cell, "parking", 180)
    assert cell.stop()
    assert cell.wait_idle(30) and cell.state == "stopped"
    world = cell.world
    assert np.abs(world.read_joints() - world.q_ready).max() > 0.05, "stopped before the arm was parked"
    assert _held(world) < 2e-3
    # the next command moves the cell again
    cell.reset().result(timeout=60)
    assert cell.wait_idle(60) and cell.state == "idle"


@pytest.mark.slow
def test_floods_of_clicks_and_resets_queue_one_command_each(cell):
    """1000 malformed clicks are refused at once; of 1000 good clicks one waits and the rest are refused; 1000
    resets are one pending reset (the last scene asked for wins)."""
    assert cell.wait_idle(60)
    bad = [(float("nan"), 1.0), (float("inf"), 2.0), ("x", 3.0), (None, None), (1e308 * 10, 0.0)]
    futures = [cell.click(*bad[k % len(bad)]) for k in range(1000)]
    assert all(f.done() and isinstance(f.exception(), SegmentationError) for f in futures)
    assert cell._commands.qsize() == 0
    cell.stop()  # (the resets below queue behind nothing)
    resets = [cell.reset(SceneChoice("cabinet", 0, k % 4)) for k in range(1000)]
    assert cell._commands.qsize() <= 1 and len({id(f) for f in resets}) <= 2
    assert resets[-1].result(timeout=60).door == 3
    assert cell.wait_idle(60)
    first = cell.click(320.0, 240.0)
    refused = [cell.click(320.0, 240.0) for _ in range(999)]
    assert sum(isinstance(f.exception(timeout=1), BusyError) for f in refused if f.done()) >= 990
    cell.stop()
    try:
        first.result(timeout=30)
    except Exception:  # noqa: BLE001 -- stopped or refused: either way it was the only one
        pass
    assert cell.wait_idle(60)
    cell.reset(SceneChoice("cabinet", 0, 2)).result(timeout=60)


@pytest.mark.slow
def test_hold_open_waits_for_close(cell):
    cell.reset(SceneChoice("cabinet", 0, 2)).result(timeout=60)
    config = replace(ControllerConfig(), hold_open=True)
    cell.click_handle(2, config).result(timeout=30)
    deadline = time.monotonic() + 120
    while cell.state != "hold" and time.monotonic() < deadline:
        time.sleep(0.02)
    assert cell.state == "hold"
    opened = cell.world.part_joint_positions()[2]
    time.sleep(1.0)
    assert cell.state == "hold" and abs(cell.world.part_joint_positions()[2] - opened) < 2e-3
    assert cell.close()
    assert cell.wait_idle(120)
    summary = cell.last_outcome
    assert summary.result.state is TrialState.SUCCEEDED and summary.success
    assert cell.world.part_joint_positions()[2] < 0.2 * opened, "Close closed the drawer"


@pytest.mark.slow
def test_the_auto_demo_opens_the_doors_in_turn_resetting_between_trials():
    from app.kiosk import AutoDemo

    with Cell(CellConfig(real_time=False)) as kiosk_cell:
        demo = AutoDemo(kiosk_cell, pause=0.1, doors=(2, 3))
        demo.start()
        deadline = time.monotonic() + 240
        while len(demo.results) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        demo.stop()
        assert kiosk_cell.wait_idle(120)
    assert [door for door, _ in list(demo.results)[:2]] == [2, 3]
    for door, summary in list(demo.results)[:2]:
        assert summary.part_index == door and summary.success, summary.result.reason


# ---------------------------------------------------------------------------------------------------- headless
@pytest.mark.slow
@pytest.mark.parametrize("door", [0, 1, 2, 3])
def test_the_headless_scripted_click_opens_each_cabinet_door(door, capsys):
    code = run_headless(Args(headless=True, handle=door))
    out = capsys.readouterr().out
    assert code == 0, out
    assert '"success": true' in out


def test_headless_arguments_are_checked(capsys, tmp_path):
    assert run_headless(Args(headless=True)) == 2
    assert run_headless(Args(headless=True, click="12;30")) == 2
    assert run_headless(Args(headless=True, click="1,2", object="spaceship")) == 2
    assert "unknown --object" in capsys.readouterr().err
    assert run_headless(Args(headless=True, handle=7)) == 2  # the cabinet has doors 0..3
    assert "7" in capsys.readouterr().err
    damaged = tmp_path / "flow.pt"
    damaged.write_bytes(b"not a weights file")
    assert run_headless(Args(headless=True, handle=1, prior="network", weights=damaged)) == 2
    assert str(damaged) in capsys.readouterr().err


@pytest.mark.slow
def test_a_refused_headless_click_exits_2_and_says_why(capsys, tmp_path):
    """A pixel on no part (the image's corner: the floor far off, a depth hole) moves nothing: exit 2, the reason in
    the JSON line, no success."""
    assert run_headless(Args(headless=True, click="5,5", runs_dir=tmp_path / "runs")) == 2
    figures = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert figures["failure"] == "CLICK_REFUSED" and figures["success"] is False and figures["reason"]


@pytest.mark.slow
def test_a_damaged_weights_file_refuses_the_click_and_the_cell_serves_on(tmp_path):
    """A trial is recorded; then the weights file is damaged: the network-prior click is refused naming the file,
    no episode is begun, the recorded one is untouched, and the cell still loads scenes."""
    from pipeline.recording.episode import list_episodes, read_episode

    runs = tmp_path / "runs"
    config = CellConfig(real_time=False, runs_dir=runs)
    with Cell(config) as s:
        assert s.wait_idle(60)
        assert s.run_click(handle=2).success
    (recorded,) = list_episodes(runs)
    before = recorded.path.read_bytes()
    damaged = tmp_path / "flow.pt"
    damaged.write_bytes(b"\x80\x04 truncated")
    with Cell(replace(config, click=ClickConfig(prior="network", weights=damaged))) as s:
        assert s.wait_idle(60)
        with pytest.raises(ValueError, match="flow.pt"):
            s.click_handle(2).result(timeout=60)
        assert s.wait_idle(30) and s.state == "idle"
        assert s.reset(SceneChoice("cabinet", 0, 1)).result(timeout=60) == SceneChoice("cabinet", 0, 1)
    assert [i.path for i in list_episodes(runs)] == [recorded.path]
    assert recorded.path.read_bytes() == before and read_episode(recorded.path).end["success"]


@pytest.mark.slow
def test_nan_depth_is_a_hole_not_a_crash():
    """NaN depth over door 3's handle and over the whole top half of the image: a click on that handle is refused
    with a reason, a click on door 2's handle still selects the part and builds a finite prior. NaN speckle over
    the whole image (10 % of the pixels) fragments the part for the geometric segmenter: the click is refused with a
    reason, not a crash; the default segmenter takes it or refuses it, never crashes."""
    from pipeline.perception.click import ClickConfig, interpret_click
    from sim import objects
    from sim.segmentation import click_pixel, robot_mask
    from sim.trial import emulated_click
    from sim.world import World

    world = World(objects.ambiguous_cabinet())
    rng = np.random.default_rng(0)
    frame = world.read_camera()
    exclude = robot_mask(world, frame)
    uv2 = click_pixel(frame, emulated_click(world, 2, rng))
    u3, v3 = click_pixel(frame, emulated_click(world, 3, rng))
    depth = frame.depth.copy()
    depth[: int(uv2[1]) - 60] = np.nan
    depth[int(v3) - 25 : int(v3) + 25, int(u3) - 25 : int(u3) + 25] = np.nan
    holed = replace(frame, depth=depth)
    with pytest.raises(SegmentationError):
        interpret_click(holed, (u3, v3), rng, exclude=exclude)
    clicked = interpret_click(holed, uv2, rng, exclude=exclude)
    assert np.all(np.isfinite(clicked.points_world)) and len(clicked.prior.points_world) > 50
    assert np.all(np.isfinite(clicked.prior.flow_world))
    speckled = frame.depth.copy()
    speckled[rng.uniform(size=speckled.shape) < 0.1] = np.nan
    with pytest.raises(SegmentationError, match="pixels"):  # the geometric segmenter: the front is fragmented
        interpret_click(replace(frame, depth=speckled), uv2, rng, ClickConfig(segmenter="geometric"), exclude=exclude)
    try:  # the default's network was trained on holed depth: it takes such a click (or refuses it with a reason)
        speckle_click = interpret_click(replace(frame, depth=speckled), uv2, rng, exclude=exclude)
    except SegmentationError as err:
        assert err.reason
    else:
        assert np.all(np.isfinite(speckle_click.prior.flow_world)) and speckle_click.mask.any()


@pytest.mark.slow
def test_the_watchdog_reports_a_silent_cell_thread():
    """A sink that blocks the cell's thread for 3 s (a hung driver call would look the same): the watchdog,
    set to 1 s, reports it once, from its own thread; the cell then carries on."""
    from sim.cell import Message, Snapshot

    class Hang:
        def __init__(self) -> None:
            self.armed, self.hung, self.messages = False, False, []

        def __call__(self, event) -> None:
            if isinstance(event, Snapshot) and self.armed and not self.hung:
                self.hung = True
                time.sleep(3.0)
            elif isinstance(event, Message):
                self.messages.append((event.text, event.error))

    hang = Hang()
    with Cell(CellConfig(real_time=True, watchdog=1.0, runs_dir=None), [hang]) as s:
        assert s.wait_idle(60)
        time.sleep(1.5)
        before, hang.armed = s.stalls, True  # (loading the scene may take longer than 1 s itself)
        deadline = time.monotonic() + 60
        while not (hang.hung and s.stalls > before) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.5)
        assert s.stalls == before + 1
        assert any(error and "not responding" in text for text, error in hang.messages)
        t, deadline = s.world.time, time.monotonic() + 10.0  # the sink sleeps 3 s, about as long as the test so far
        while s.world.time <= t and time.monotonic() < deadline:
            time.sleep(0.05)
        assert s.world.time > t  # it carries on once the sink returns
    with pytest.raises(ValueError, match="watchdog"):
        CellConfig(watchdog=0.0)


@pytest.mark.slow
def test_the_cell_warms_up_the_flow_network_before_the_first_click():
    """Its first call costs ~1.5 s of torch set-up: a cell loads and runs it at start, not at the first click."""
    from pipeline.perception import flow

    flow._PREDICTORS.clear()
    with Cell(CellConfig(real_time=False, runs_dir=None)) as s:
        assert s.config.click.prior == "network"
        assert s.warmed_up.wait(60)
        assert flow.WEIGHTS.resolve() in flow._PREDICTORS  # loaded, and run once, before anyone clicked
        assert s.last_outcome is None
