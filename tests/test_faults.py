"""Injected faults (sim.faults) and what the controller does about them: a slipping grip is re-grasped and the
estimate survives it, noise bursts and lost joint readings are ridden out, a locked part fails cleanly below the
force limit, a part that opens part way ends at its stop and closes again."""

from __future__ import annotations

import pytest

from pipeline.control.controller import ControllerConfig, Failure, TrialState
from sim.faults import FaultConfig


def _cabinet_trial(door: int, seed: int, faults: FaultConfig, runs_dir=None, controller=None):
    from sim import objects
    from sim.trial import TrialConfig, run_trial

    mine = {} if controller is None else {"controller": controller}  # None: TrialConfig's default controller
    return run_trial(objects.ambiguous_cabinet(), door, seed, config=TrialConfig(faults=faults, runs_dir=runs_dir,
                                                                                 **mine))  # fmt: skip


def test_fault_and_controller_settings_refuse_nonsense():
    for bad, match in [
        ({"grasp_hold_force": -1.0}, "grasp_hold_force"),
        ({"drop_rate": 1.0}, "drop_rate"),
        ({"open_limit": 0.0}, "open_limit"),
        ({"noise_burst_rate": float("nan")}, "noise_burst_rate"),
    ]:
        with pytest.raises(ValueError, match=match):
            FaultConfig(**bad)
    for bad, match in [
        ({"max_force": 15.0}, "force_threshold < force_trip"),
        ({"opening_speed": 0.0}, "opening_speed"),
        ({"timeout": float("inf")}, "timeout"),
        ({"slip_drop": 1.5}, "slip_drop"),
    ]:
        with pytest.raises(ValueError, match=match):
            ControllerConfig(**bad)


@pytest.mark.slow
@pytest.mark.parametrize("door", [0, 3])
def test_a_slipping_grip_is_regrasped_and_the_part_still_opens(door, tmp_path):
    """A grip that gives way above 12 N (the pull regulates up to 20 N): the hinged door slips at its stop, the
    sliding door on its first, blocked pull. Each slip is detected, the slid measurements are dropped from the
    estimate (the episode records the rollback), the hand takes hold again and the part opens, the axis right."""
    from pipeline.recording.episode import list_episodes, read_episode, replay

    # the fixed law: the adapted effort (the default) pulls the hinged door with less than 12 N, and nothing slips
    outcome = _cabinet_trial(door, 0, FaultConfig(grasp_hold_force=12.0), tmp_path, ControllerConfig(effort=None))
    r = outcome.result
    assert outcome.success and r.slips >= 1, (r.reason, r.slips)
    assert r.state is TrialState.SUCCEEDED, r.reason
    assert outcome.joint_type_correct and outcome.axis_error_deg < 5.0, outcome.axis_error_deg
    assert r.max_force < ControllerConfig().max_force
    ep = read_episode(list_episodes(tmp_path)[0].path)
    assert len(ep.of("slip")) == r.slips and len(ep.of("rollback")) >= 1
    assert all(p["free"] for p in ep.of("probe") if any(abs(s["t"] - p["t"]) < 1e-9 for s in ep.of("slip")))
    assert replay(ep).reproduced  # the rollbacks replay too


@pytest.mark.slow
def test_noise_bursts_and_lost_joint_readings_are_ridden_out():
    """Sensor-noise bursts (one a second on average, 20x the noise) and 5 % of the joint readings lost: the drawer
    still opens, and the lost readings were seen and skipped."""
    outcome = _cabinet_trial(2, 0, FaultConfig(noise_burst_rate=1.0, drop_rate=0.05))
    r = outcome.result
    assert outcome.success and r.state is TrialState.SUCCEEDED, r.reason
    assert r.dropped_readings > 50  # 5 % of some 2000 joint readings were lost, and each was seen
    assert outcome.axis_error_deg < 5.0


@pytest.mark.slow
def test_a_locked_part_fails_cleanly_below_the_force_limit():
    """The drawer is locked: the controller tries its force factors, then gives up with NO_MOTION; the wrist force
    never came near the configured maximum, and the hand let go."""
    outcome = _cabinet_trial(2, 0, FaultConfig(locked=True, part=2))
    r = outcome.result
    assert r.failure is Failure.NO_MOTION, r.reason
    assert outcome.opened_fraction < 0.02
    assert r.max_force < ControllerConfig().force_trip * ControllerConfig().max_force
    assert r.force_factors == ControllerConfig().max_force_factors


@pytest.mark.slow
def test_a_part_that_opens_part_way_ends_at_its_stop_and_closes_again():
    """The drawer stops at 40 % of its range: opening ends at the stop ("limit"), the drawer is closed again, and
    the trial is scored as not opened (40 % < 90 %) without a failure."""
    outcome = _cabinet_trial(2, 0, FaultConfig(open_limit=0.4, part=2))
    r = outcome.result
    assert r.state is TrialState.SUCCEEDED and r.reason.startswith("limit"), r.reason
    assert 0.35 < outcome.opened_fraction < 0.42, outcome.opened_fraction
    assert not outcome.success
    assert outcome.closed_to < 0.02


@pytest.mark.slow
def test_a_lost_wrist_sensor_ends_the_trial_instead_of_reusing_its_last_reading():
    """The wrist sensor reads NaN from the grasp on: the trial fails with SENSOR_LOST within the dropout timeout
    (it used to pull on with the last reading forever), the hand let go."""
    outcome = _cabinet_trial(2, 0, FaultConfig(wrench_lost=True))
    r = outcome.result
    assert r.failure is Failure.SENSOR_LOST and "wrist force" in r.reason, r.reason
    assert r.dropped_readings >= 1 and outcome.opened_fraction < 0.1  # 0.25 s of pulling on the last reading


@pytest.mark.slow
def test_a_bump_during_the_approach_trips_the_force_limit_and_the_arm_lets_go():
    """80 N on the wrist 0.3 s into the approach, long before the hand holds anything: the force limit holds in
    that phase too (it used to be read only while pulling)."""
    c = ControllerConfig()
    outcome = _cabinet_trial(2, 0, FaultConfig(bump_force=80.0, bump_at=0.3))
    r = outcome.result
    assert r.failure is Failure.FORCE_LIMIT, r.reason
    assert r.duration < 1.0 and c.force_trip * c.max_force < r.max_force < 85.0
    assert outcome.opened_fraction < 0.02


@pytest.mark.slow
def test_an_error_inside_the_trial_relaxes_the_arm_and_lets_go():
    """A recorder that cannot write (a full disk) raises mid-pull: the error reaches the caller, and before it
    does the arm holds where it is and the gripper opens."""
    import numpy as np

    from pipeline.control.controller import OpeningController
    from pipeline.control.motion import ArmKinematics
    from pipeline.perception.click import ClickConfig
    from sim import objects
    from sim.perception import Perception
    from sim.segmentation import click_pixel
    from sim.trial import TrialRunner, click_in_view
    from sim.world import TOOL_OFFSET, World

    world = World(objects.model(objects.ambiguous_cabinet()))
    rng = np.random.default_rng(0)
    frame, click_world = click_in_view(world, 2, rng, 0.0)
    accepted = TrialRunner(world, perception=Perception(ClickConfig(prior="heuristic"))).accept(
        frame, click_pixel(frame, click_world), rng
    )
    written = []

    def recorder(event: str, **fields) -> None:
        written.append(event)
        if event == "kinematic":
            raise OSError(28, "No space left on device")

    controller = OpeningController(world, ArmKinematics(tool_offset=TOOL_OFFSET), accepted.T_world_grasp,
                                   accepted.clicked.prior, recorder=recorder)  # fmt: skip
    with pytest.raises(OSError, match="No space left"):
        controller.run()
    assert not world.grasping, "the hand let go"
    q = world.read_joints()
    for _ in range(200):
        world.step()
    assert np.abs(world.read_joints() - q).max() < 5e-3, "the arm holds where it was"
