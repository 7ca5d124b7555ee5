"""The hand is watched whenever it holds something or moves: a hand a Stop left on a handle lets go above the trip
force, the park ends on Stop, force or its time limit, and the retreat after a release halts on Stop."""

import math
import time

import numpy as np
import pytest

from sim.cell import CABINET, Cell, CellConfig, CellState, GripWatch, Message, SceneChoice, StateChanged, park_arm
from sim.faults import SpringBack


class _Hand:
    """A stand-in world for the grip watch: a grasp and a wrist force the test sets."""

    dt = 0.01

    def __init__(self) -> None:
        self.grasping, self.force, self.commands = True, 0.0, []

    def read_wrench(self) -> np.ndarray:
        return np.array([self.force, 0, 0, 0, 0, 0], dtype=float)

    def open_gripper(self) -> None:
        self.grasping = False

    def read_joints(self) -> np.ndarray:
        return np.zeros(7)

    def command_joints(self, q) -> None:
        self.commands.append(np.array(q))


def test_the_grip_watch_lets_go_above_the_trip_force_or_when_the_force_goes_unread():
    hand, watch = _Hand(), GripWatch(trip_force=51.0, max_dropped=0.25)
    for force in (0.0, 30.0, 50.9):
        hand.force = force
        assert not watch.watch(hand) and hand.grasping
    hand.force = 51.5
    assert watch.watch(hand) and not hand.grasping and watch.released == 1 and "52 N" in watch.last
    assert not watch.watch(hand)  # nothing held: nothing to do
    hand.grasping, hand.force = True, math.nan
    steps = [watch.watch(hand) for _ in range(30)]
    assert steps.index(True) in (24, 25) and not hand.grasping  # 0.25 s of NaN readings tolerated, then it lets go
    assert "unread" in watch.last


class _Arm:
    """A stand-in robot for the park: joints that follow the command, a wrist force from a function of time."""

    dt = 0.01

    def __init__(self, force=lambda t: 0.0, frozen: bool = False) -> None:
        self.q, self.t, self.force, self.frozen, self.steps = np.ones(7), 0.0, force, frozen, 0

    def open_gripper(self) -> None:
        pass

    def read_joints(self) -> np.ndarray:
        return self.q.copy()

    def read_wrench(self) -> np.ndarray:
        return np.array([self.force(self.t), 0, 0, 0, 0, 0], dtype=float)

    def command_joints(self, q) -> None:
        if not self.frozen:
            self.q = np.array(q)

    def step(self) -> None:
        self.t += self.dt
        self.steps += 1


def test_the_park_ends_on_stop_force_or_its_time_limit():
    arm = _Arm()
    assert park_arm(arm, 1.0, lambda: False, np.zeros(7), trip_force=51.0) is None and np.allclose(arm.q, 0)
    arm = _Arm(force=lambda t: 80.0 * t)  # something in the way: the force climbs 80 N/s
    ended = park_arm(arm, 1.0, lambda: False, np.zeros(7), trip_force=51.0)
    assert "51 N" in ended and 0.62 <= arm.t <= 0.66 and 0 < arm.q[0] < 1
    arm = _Arm()
    ended = park_arm(arm, 1.0, lambda: arm.t >= 0.3, np.zeros(7), trip_force=51.0)
    assert ended == "Stop pressed" and math.isclose(arm.t, 0.3, abs_tol=0.011)
    arm = _Arm()
    ended = park_arm(arm, 1.0, lambda: False, np.zeros(7), trip_force=51.0, timeout=0.5)
    assert "longer than 0.5 s" in ended and arm.steps == 50


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    with Cell(CellConfig(scene=SceneChoice(CABINET, 0, 0), runs_dir=tmp_path_factory.mktemp("runs"), real_time=False,
                         base="fixed")) as cell:  # fmt: skip
        assert cell.wait_idle(120)
        yield cell


def _wait(condition, seconds: float) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.01)
    return False


@pytest.mark.slow
def test_a_stop_during_the_retreat_halts_the_arm_there(cell):
    def stop_at_release(event) -> None:  # on the cell's thread, as the trial enters RELEASE
        if isinstance(event, StateChanged) and getattr(event.state, "name", "") == "RELEASE":
            cell.stop()

    cell.subscribe(stop_at_release)
    try:
        outcome = cell.run_click(handle=0)
    finally:
        cell.sinks.remove(stop_at_release)
    assert outcome.result.state.name == "SUCCEEDED", outcome.result.reason
    assert "the retreat ended early (stopped" in outcome.result.reason
    assert cell.state is CellState.STOPPED  # held where the Stop found it: no park after a Stop
    assert np.abs(cell.world.read_joints() - cell.world.q_ready).max() > 0.05


@pytest.mark.slow
def test_a_hand_left_on_a_spring_loaded_door_after_a_stop_lets_go_at_the_trip_force(cell):
    messages = []
    cell.subscribe(lambda event: isinstance(event, Message) and messages.append(event.text))
    future = cell.click_handle(0)
    future.result(timeout=120)
    assert _wait(lambda: cell.state.name == "PULL" and cell.world.part_joint_positions()[0] > 0.25, 120)
    cell.stop()
    assert _wait(lambda: cell.state is CellState.STOPPED, 30) and cell.world.grasping
    released_before = cell._grip.released
    time.sleep(0.5)
    assert cell.world.grasping and cell._grip.released == released_before  # held, under the limit

    spring = SpringBack(lambda: cell.world, 0, rate=100.0)  # [N m/rad per s] a door closer engaging
    cell.subscribe(spring)
    try:
        assert _wait(lambda: not cell.world.grasping, 30), "the hand still holds the door"
    finally:
        cell.sinks.remove(spring)
    assert cell._grip.released == released_before + 1
    assert _wait(lambda: any("it let go" in text for text in messages), 5), messages[-3:]
    trip = cell.config.controller.force_trip * cell.config.controller.max_force
    assert f"(the limit is {trip:.0f} N)" in cell._grip.last
    let_go_at = float(cell._grip.last.split(" at ")[1].split(" N")[0])
    assert trip <= let_go_at < cell.config.controller.max_force, cell._grip.last  # before the 60 N maximum


@pytest.mark.slow
def test_a_stop_holds_the_arm_at_once_while_the_controller_is_busy(cell, monkeypatch):
    """The cell's thread stalls for a second mid-pull (a slow solve); a Stop pressed meanwhile holds the arm within
    milliseconds, and nothing the controller sends afterwards moves it."""
    from sim.cell import EstimateUpdated
    from sim.world import World

    commands = []
    original = World.command_joints

    def logged(world, q, qd=None):
        commands.append((time.monotonic(), np.array(q), qd is not None and bool(np.any(np.abs(qd) > 1e-12))))
        original(world, q, qd)

    monkeypatch.setattr(World, "command_joints", logged)
    stalled = []

    def stall(event) -> None:  # on the cell's thread
        if isinstance(event, EstimateUpdated) and cell.state.name == "PULL" and not stalled:
            stalled.append(time.monotonic())
            time.sleep(1.0)

    cell.subscribe(stall)
    try:
        cell.click_handle(0).result(timeout=120)
        assert _wait(lambda: bool(stalled), 120)
        time.sleep(0.2)  # the cell's thread is asleep in the sink
        pressed = time.monotonic()
        cell.stop()
        held_after = time.monotonic() - pressed
        assert _wait(lambda: cell.state is CellState.STOPPED, 30)
    finally:
        cell.sinks.remove(stall)
    after = [(t, q, moving) for t, q, moving in commands if t >= pressed]
    assert after and after[0][0] - pressed < 0.05 and held_after < 0.05  # the hold, at once
    assert len(after) == 1 and not after[0][2]  # and nothing after it: the controller's commands were dropped
