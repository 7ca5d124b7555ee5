"""The controller's parts alone: the state diagram against the code that follows it, each event detector on a
stream of samples shaped like the ones a trial measures, and the admittance law as the pure function it is."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pipeline import screw
from pipeline.control import controller
from pipeline.control.admittance import admittance_command
from pipeline.control.events import (
    BlockedDetector,
    EventKind,
    Sample,
    SlipDetector,
    StallDetector,
    WorkspaceEdgeDetector,
)
from pipeline.control.states import TRANSITIONS, TrialState, allowed, diagram

DT = 1 / 240


def samples(forces, p=None, moving=True, dt=DT, **fields):
    """One Sample per force magnitude (along -x: against a pull along +x), the hand at ``p`` (K, 3) or still."""
    p = np.zeros((len(forces), 3)) if p is None else np.asarray(p)
    return [Sample(k * dt, dt, np.array([-f, 0.0, 0.0]), p[k], moving, resistance=f, **fields)
            for k, f in enumerate(forces)]  # fmt: skip


def first_event(detector, stream):
    for sample in stream:
        event = detector.update(sample)
        if event is not None:
            return event
    return None


# ------------------------------------------------------------------------------------------------ the diagram
def test_the_docstring_shows_the_transition_table_the_controller_enforces():
    assert diagram() in controller.__doc__
    terminal = {TrialState.SUCCEEDED, TrialState.FAILED}
    for state in TrialState:
        if state not in terminal:
            assert allowed(state, TrialState.FAILED), f"{state.name} cannot fail"
    assert [a for a, b, _ in TRANSITIONS if b is TrialState.SUCCEEDED] == [TrialState.RELEASE]
    assert not any(a in terminal for a, _, _ in TRANSITIONS), "nothing leaves a terminal state"


def test_a_transition_not_in_the_table_is_refused():
    from pipeline.control.motion import ArmKinematics

    trial = controller.OpeningController(None, ArmKinematics(), np.eye(4), None)
    assert trial.state is TrialState.APPROACH
    trial.state = TrialState.GRASP  # in the table
    with pytest.raises(RuntimeError, match="GRASP -> SUCCEEDED"):
        trial.state = TrialState.SUCCEEDED


# ------------------------------------------------------------------------------------------------ events
SLIP = {"window": 0.15, "min_force": 4.0, "drop": 0.25, "holdoff": 1.0}


def test_a_slip_is_a_force_falling_from_its_peak_within_the_window():
    # the pull builds to 15 N over 0.5 s, then the fingers come off: 15 -> 1 N in 20 ms
    build = list(np.linspace(0.0, 15.0, 120))
    fall = list(np.linspace(15.0, 1.0, 5)) + [1.0] * 20
    event = first_event(SlipDetector(0.0, **SLIP), samples(build + fall))
    assert event is not None and event.kind is EventKind.SLIP_SUSPECTED
    assert event.peak == pytest.approx(15.0) and event.t_peak == pytest.approx(119 * DT)
    assert event.t <= (120 + 10) * DT  # seen within a few steps of the fall


def test_a_force_easing_off_slowly_or_staying_low_is_no_slip():
    easing = list(np.linspace(15.0, 1.0, 240))  # a part that gives way over a second
    assert first_event(SlipDetector(0.0, **SLIP), samples(easing)) is None
    low = [3.0] * 50 + [0.2] * 50  # below slip_min_force: a grip does not slip there
    assert first_event(SlipDetector(0.0, **SLIP), samples(low)) is None


def test_after_a_probe_found_the_part_held_the_slip_detector_waits_then_looks_once_more():
    # the probe says held, but the force never comes back: at the holdoff's end the same slip is suspected again
    stream = samples(list(np.linspace(0.0, 15.0, 120)) + [1.0] * 400)
    detector = SlipDetector(0.0, **SLIP)
    event = first_event(detector, stream)
    detector.held(event.t, event)
    later = [s for s in stream if s.t > event.t]
    again = first_event(detector, later)
    assert again is not None and again.t == pytest.approx(event.t + SLIP["holdoff"], abs=2 * DT)
    assert (again.peak, again.t_peak) == (event.peak, event.t_peak)  # the rollback goes back to the first fall
    detector.held(again.t, again)  # found held twice: that peak is not looked at a third time
    assert first_event(detector, [s for s in stream if s.t > again.t]) is None


def test_fingers_that_come_off_during_the_holdoff_are_a_slip_at_its_end():
    # held at the probe; the pull loads the grip to 12 N again and the fingers come off 0.3 s later (12 -> 0.5 N)
    stream = samples(list(np.linspace(0.0, 15.0, 120)) + [1.0] * 4 + [12.0] * 70 + [0.5] * 400)
    detector = SlipDetector(0.0, **SLIP)
    event = first_event(detector, stream)
    detector.held(event.t, event)
    again = first_event(detector, [s for s in stream if s.t > event.t])
    assert again is not None and again.t == pytest.approx(event.t + SLIP["holdoff"], abs=2 * DT)
    assert again.peak == pytest.approx(12.0) and again.t_peak > event.t  # the fall during the holdoff
    # a pull that keeps carrying load through the holdoff is no slip
    steady = samples(list(np.linspace(0.0, 15.0, 120)) + [1.0] * 4 + [12.0] * 400)
    detector = SlipDetector(0.0, **SLIP)
    event = first_event(detector, steady)
    detector.held(event.t, event)
    assert first_event(detector, [s for s in steady if s.t > event.t]) is None


def test_the_start_up_transient_is_not_a_slip():
    transient = [12.0] * 5 + [1.0] * 20  # within slip_window of the motion's start
    assert first_event(SlipDetector(0.0, **SLIP), samples(transient)) is None


def test_a_pull_held_at_the_threshold_without_moving_is_blocked():
    detector = BlockedDetector(threshold=20.0, fraction=0.8, time=0.3)
    stream = samples([10.0] * 24 + [18.0] * 100, moving=False)
    event = first_event(detector, stream)
    assert event is not None and event.kind is EventKind.BLOCKED
    assert 24 * DT + 0.2 <= event.t <= 24 * DT + 0.3 + 2 * DT  # once the last 0.3 s average above 16 N
    assert 16.0 < -event.force[0] <= 18.0 and not event.force[1:].any()  # the mean force over them
    # the same force once the part moves is the joint's stop, for the stall detector: not blocked
    moving = BlockedDetector(threshold=20.0, fraction=0.8, time=0.3)
    assert first_event(moving, samples([18.0] * 200, moving=True)) is None
    # a force that drops off for a while is not blocked ...
    drops = BlockedDetector(threshold=20.0, fraction=0.8, time=0.3)
    assert first_event(drops, samples(([18.0] * 40 + [5.0] * 40) * 3, moving=False)) is None
    # ... but the pull swinging at a stiff stop (10-34 N, three times a second) is: the dips do not reset it
    k = np.arange(240)
    swinging = BlockedDetector(threshold=20.0, fraction=0.8, time=0.3)
    assert first_event(swinging, samples(22.0 + 12.0 * np.sin(2 * np.pi * 3.0 * k * DT), moving=False)) is not None


def test_a_jammed_grasp_swinging_the_hand_is_blocked_after_the_hold_and_a_spike_at_once():
    """Measured on an outside cabinet: a hinge prior near-right but too near the handle jammed the grasp; the force
    swung 17-46 N across the door at 3 Hz and the hand +-2 mm with it -- never still, never 5 mm from the grasp."""
    k = np.arange(2400)
    t = k * DT
    force = 30.0 + 12.0 * np.sin(2 * np.pi * 3.0 * t)
    swing = np.c_[np.zeros_like(t), 0.002 * np.sin(2 * np.pi * 3.0 * t), np.zeros_like(t)]
    stream = samples(force, swing, moving=False)
    assert first_event(BlockedDetector(threshold=20.0, fraction=0.8, time=0.3), stream) is None  # the old rule
    event = first_event(BlockedDetector(threshold=20.0, fraction=0.8, time=0.3, hold=2.0), stream)
    assert event is not None and 2.3 - 2 * DT <= event.t <= 2.3 + 2 * DT  # the window filled at 0.3 s, then 2 s
    assert -event.force[0] == pytest.approx(30.0, abs=1.5)  # the mean reaction over the window
    spiked = first_event(BlockedDetector(threshold=20.0, fraction=0.8, time=0.3, hold=2.0, spike=40.0), stream)
    assert spiked is not None and spiked.t < 0.1 and -spiked.force[0] >= 40.0  # the first swing past 40 N
    # a part giving way slowly under the same force gets 5 mm from the grasp (moving) before the hold is up
    creep = np.c_[0.008 * t, np.zeros((len(t), 2))]  # 8 mm/s: 2.4 mm over a window, not still
    slow = [replace(x, moving=bool(np.linalg.norm(x.p_hand) > 0.005)) for x in samples([25.0] * 2400, creep)]
    assert first_event(BlockedDetector(threshold=20.0, fraction=0.8, time=0.3, hold=2.0), slow) is None


def test_a_force_across_the_pull_counts_toward_blocked():
    # a part held every way: the reaction is mostly across the pull (resistance 4 N, the whole force 19 N)
    across = [Sample(k * DT, DT, np.array([-4.0, 0.0, 18.6]), np.zeros(3), False, resistance=4.0) for k in range(200)]
    event = first_event(BlockedDetector(threshold=20.0, fraction=0.8, time=0.3), across)
    assert event is not None and event.kind is EventKind.BLOCKED
    np.testing.assert_allclose(event.force, [-4.0, 0.0, 18.6])  # the whole reaction, for the force factor


def _estimate(v_B, cov_v_B, T_world_base=None):
    from pipeline.estimation.estimator import ArticulationEstimate

    cov = np.zeros((6, 6))
    cov[:3, :3] = cov_v_B
    T = np.eye(4) if T_world_base is None else T_world_base
    return ArticulationEstimate(np.r_[v_B, 0.0, 0.0, 0.0], np.sqrt(np.diag(cov)), cov, "prismatic",
                                T[:3, :3] @ v_B, T[:3, 3], np.zeros(0), T)  # fmt: skip


def test_after_a_blocked_pull_the_next_is_the_likeliest_direction_not_refused():
    from pipeline.control.explore import direction_distance, next_pull_direction

    # the estimate says -y, confidently in z, less so in x: the paper's sliding door
    est = _estimate(np.array([0.0, -1.0, 0.0]), np.diag([0.3, 1e-4, 0.01]) ** 2)
    assert next_pull_direction(est, []) == pytest.approx([0.0, -1.0, 0.0])  # nothing refused: follow it
    first = next_pull_direction(est, [np.array([0.0, -1.0, 0.0])])
    assert abs(first[0]) == pytest.approx(1.0)  # across the widest std (x), not z
    second = next_pull_direction(est, [np.array([0.0, -1.0, 0.0]), first])
    assert second == pytest.approx(-first)  # then x the other way
    # swinging round through the wide x to the reverse (pi / 0.3) is likelier than a quarter turn to z (pi/2 / 0.01)
    third = next_pull_direction(est, [np.array([0.0, -1.0, 0.0]), first, second])
    assert third == pytest.approx([0.0, 1.0, 0.0])
    confident = _estimate(np.array([0.0, -1.0, 0.0]), np.diag([0.02, 1e-4, 0.02]) ** 2)  # as narrow every way
    assert direction_distance(confident, np.array([0.0, 1.0, 0.0])) > direction_distance(
        confident, np.array([0.0, 0.0, 1.0])
    )  # ... while for a confident estimate the reverse comes after every quarter turn
    refused = [np.array([0.0, -1.0, 0.0]), first, second, third]
    assert abs(next_pull_direction(est, refused)[2]) == pytest.approx(1.0)
    assert next_pull_direction(est, [*refused, np.array([0.0, 0, 1.0]), np.array([0.0, 0, -1.0])]) is None
    # directions come back in the world frame: B turned 90 degrees about z
    T = np.eye(4)
    T[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    turned = _estimate(np.array([0.0, -1.0, 0.0]), np.diag([0.3, 1e-4, 0.01]) ** 2, T)
    assert next_pull_direction(turned, []) == pytest.approx([1.0, 0.0, 0.0])


def test_no_progress_against_resistance_is_the_stop_and_without_it_the_workspace_edge():
    still = np.zeros((240, 3))
    stop = first_event(StallDetector(0.0, np.zeros(3), time=0.5, distance=0.002, pull_force=10.0),
                       samples([15.0] * 240, still))  # fmt: skip
    assert stop is not None and stop.kind is EventKind.STALLED and stop.resisted
    edge = first_event(StallDetector(0.0, np.zeros(3), time=0.5, distance=0.002, pull_force=10.0),
                       samples([2.0] * 240, still))  # fmt: skip
    assert edge is not None and not edge.resisted
    # 6 cm/s of progress: no stall
    p = np.outer(np.arange(480) * DT * 0.06, [1.0, 0.0, 0.0])
    going = StallDetector(0.0, np.zeros(3), time=0.5, distance=0.002, pull_force=10.0)
    assert first_event(going, samples([15.0] * 480, p)) is None


def test_the_workspace_edge_crawling_pinned_or_lagging():
    lower, upper = -np.ones(7), np.ones(7)
    options = {"margin": 0.025, "min_speed_scale": 0.2, "pinned_time": 0.2, "threshold": 20.0,
               "max_tracking_error": 0.03}  # fmt: skip
    free = np.zeros(7)
    crawl = WorkspaceEdgeDetector(lower, upper, **options)
    assert crawl.update(samples([5.0], speed_scale=0.1, q_cmd=free)[0]).detail.startswith("crawling")
    pinned_q = free.copy()
    pinned_q[3] = 0.99
    pinned = WorkspaceEdgeDetector(lower, upper, **options)
    event = first_event(pinned, samples([25.0] * 100, q_cmd=pinned_q))
    assert event is not None and "pinned" in event.detail and event.t >= 0.2 - 2 * DT
    weak = WorkspaceEdgeDetector(lower, upper, **options)  # pinned, but the force stays below the threshold
    assert first_event(weak, samples([5.0] * 100, q_cmd=pinned_q)) is None
    lag = WorkspaceEdgeDetector(lower, upper, **options)
    assert "lags" in lag.update(samples([5.0], q_cmd=free, tracking_error=0.05)[0]).detail
    fine = WorkspaceEdgeDetector(lower, upper, **options)
    assert first_event(fine, samples([5.0] * 100, q_cmd=free, tracking_error=0.01)) is None


# ------------------------------------------------------------------------------------------------ the law
def test_the_pull_regulates_its_speed_on_the_resistance_and_yields_across():
    door = screw.twist_from_joint("revolute", np.array([0.0, 0.0, 1.0]), np.array([0.0, -0.5, 0.0]))
    hand = np.zeros(3)
    v = screw.velocity_at(door, hand)  # the door's free edge, 0.5 m from the hinge: along +x
    direction, speed = v / np.linalg.norm(v), np.linalg.norm(v)
    options = {"speed": 0.06, "threshold": 20.0, "pull_force": 10.0, "compliance": 0.01, "rot_compliance": 0.05}

    def along(resistance, across=0.0):
        wrench = np.r_[-resistance * direction + across * np.array([0.0, 1.0, 0.0]), 0.0, 0.0, 0.0]
        return admittance_command(direction, speed, door[3:], wrench, **options)

    assert along(0.0).velocity @ direction == pytest.approx(0.06)  # below pull_force: full speed
    assert along(10.0).velocity @ direction == pytest.approx(0.06)
    assert along(15.0).velocity @ direction == pytest.approx(0.03)  # halfway to the threshold: half speed
    assert along(20.0).velocity @ direction == pytest.approx(0.0, abs=1e-12)  # held at the threshold
    assert along(30.0).velocity @ direction == pytest.approx(-0.06)  # above it: backs off
    assert along(15.0).resistance == pytest.approx(15.0)
    # a force across the motion moves the hand with it; the rotation follows the door at the hand's speed
    command = along(0.0, across=5.0)
    assert command.velocity[1] == pytest.approx(0.05)
    np.testing.assert_allclose(command.angular_velocity, 0.06 / speed * door[3:])


# ------------------------------------------------------------------------------------------------ recorded samples
@pytest.mark.slow
def test_the_blocked_detector_on_a_recorded_blocked_pull(tmp_path):
    """A real episode: the heuristic's drawer-like pull on the sliding door is blocked before the door slides. Fed
    the episode's recorded wrist and hand samples (every 8th control step) up to the force factor the controller
    added, from the grasp on, the detector fires on its own where the controller's did, with the force the
    controller recorded."""
    from pipeline.control.controller import ControllerConfig
    from pipeline.recording.episode import read_episode
    from sim import objects
    from sim.trial import TrialConfig, run_trial

    fixed = ControllerConfig(effort=None)  # the fixed law, whose blocked detector this one mirrors (20 N, 0.8, 0.3 s)
    run_trial(objects.ambiguous_cabinet(), 3, seed=0, config=TrialConfig(prior="heuristic", runs_dir=tmp_path,
                                                                          controller=fixed))  # fmt: skip
    (path,) = tmp_path.glob("*.jsonl")
    events = read_episode(path).events
    grasped = next(i for i, e in enumerate(events) if e["event"] == "state" and e["state"] == "grasp")
    blocked_at = next(i for i, e in enumerate(events) if e["event"] == "force")
    recorded = [e for e in events[grasped:blocked_at] if e["event"] == "sample" and e["wrench"] is not None]
    after = next(e for e in events[blocked_at:] if e["event"] == "sample")  # the controller's window ends here
    before_t = recorded[-1]["t"]
    recorded.append(after)
    assert len(recorded) >= 5
    dt = recorded[1]["t"] - recorded[0]["t"]
    detector = BlockedDetector(threshold=20.0, fraction=0.8, time=0.3)
    event = None
    for e in recorded:  # from the grasp (the hand holding still, little force) to the pull the door did not follow
        event = detector.update(Sample(e["t"], dt, np.array(e["wrench"][:3]), np.array(e["p"]), False))
        if event is not None:
            break
    assert event is not None and event.t >= before_t - 0.1  # it fires where the controller's did
    factor = np.array(events[blocked_at]["force"])
    assert np.linalg.norm(event.force - factor) < 0.15 * np.linalg.norm(factor)  # with the force it recorded
