"""The adapted threshold (pipeline.control.effort): gentle first, ramping to break what holds, following the need."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.control.effort import EffortConfig, EffortSchedule, PullEffort, direction_spread, part_size

DT = 1 / 240


def _press(schedule: EffortSchedule, seconds: float, resistance=None, moving=False) -> float:
    """Press for ``seconds``: the resistance follows the threshold (the part gives nowhere) unless given."""
    threshold = schedule.threshold
    for _ in range(round(seconds / DT)):
        threshold, _ = schedule.update(DT, threshold if resistance is None else resistance, moving)
    return threshold


def test_a_part_that_gives_nowhere_is_pressed_gently_then_harder_up_to_explore_when_the_band_is_wide():
    c = EffortConfig()
    schedule = EffortSchedule(c, cap=40.8, spread=math.radians(60), need=None, moving=False)
    assert schedule.threshold == c.start and not schedule.tight
    assert _press(schedule, 0.1) < c.explore  # still ramping
    assert _press(schedule, 2.0) == pytest.approx(c.explore)  # and blocked there


def test_a_tight_band_lets_the_ramp_go_on_to_the_ceiling_to_break_a_catch():
    schedule = EffortSchedule(EffortConfig(), cap=40.8, spread=math.radians(3), need=None, moving=False)
    assert schedule.tight and schedule.ramp_to == pytest.approx(40.8)
    assert _press(schedule, 2.0) == pytest.approx(40.8)


def test_no_ramp_while_the_pull_meets_little_resistance():
    c = EffortConfig()
    schedule = EffortSchedule(c, cap=40.8, spread=math.radians(60), need=None, moving=False)
    assert _press(schedule, 1.0, resistance=0.3 * c.start) == c.start


def test_once_moving_the_threshold_follows_the_need_and_never_leaves_floor_and_cap():
    c = EffortConfig()
    schedule = EffortSchedule(c, cap=40.8, spread=math.radians(3), need=None, moving=False)
    assert _press(schedule, 2.0, resistance=1.0, moving=True) == pytest.approx(c.floor)  # a light part
    assert _press(schedule, 3.0, resistance=10.0, moving=True) == pytest.approx(c.margin * 10.0 + c.slack, rel=0.02)
    rising = [_press(schedule, 0.1, resistance=100.0, moving=True) for _ in range(3)]  # a stop: followed slowly
    assert rising[1] - rising[0] <= c.follow_rate * 0.1 + 1e-6
    assert _press(schedule, 10.0, resistance=100.0, moving=True) == pytest.approx(40.8)


def test_the_direction_spread_grows_with_the_band():
    twist = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])  # a hinge along z through the grasp frame's origin
    at = np.array([0.5, 0.0, 0.0])
    narrow = direction_spread(twist, np.eye(6) * 1e-6, np.eye(4), at)
    wide = direction_spread(twist, np.eye(6) * 1e-2, np.eye(4), at)
    assert narrow < math.radians(1.0) < wide
    with pytest.raises(ValueError, match=r"\(6,\) twist"):
        direction_spread(np.zeros(5), np.eye(6), np.eye(4), at)


def test_each_pull_refused_before_lets_the_next_ramp_go_further_up_to_the_cap():
    c = EffortConfig()
    ends = [EffortSchedule(c, cap=40.8, spread=math.radians(60), need=None, moving=False, refused=k).ramp_to
            for k in range(6)]  # fmt: skip
    assert ends[0] == c.explore and ends[1] == c.explore + c.escalate and ends[-1] == pytest.approx(40.8)


class _Estimate:
    """A drawer along +x at the grasp, known to within a few degrees (what PullEffort reads of an estimate)."""

    twist = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    band_covariance = np.diag([1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6])
    T_world_base = np.eye(4)


def _pull(size=None, closing=False) -> PullEffort:
    return PullEffort(EffortConfig(), _Estimate(), np.zeros(3), cap=40.8, need=None, closing=closing, refused=0,
                      compliance=0.01, rot_compliance=0.1, size=size)  # fmt: skip


def test_the_pull_speeds_up_from_rest_at_the_set_acceleration_not_in_one_step():
    """Set off at the full speed from rest, the hand jolts the grasp (12 N within 4 ms on a light door)."""
    effort, speed, x = _pull(), 0.06, 0.0
    given = []
    for k in range(120):  # half a second, the part giving freely (no resistance)
        allowed = effort.step(k * DT, DT, np.array([x, 0.0, 0.0]), np.zeros(3), np.array([1.0, 0, 0]), speed,
                              moving=True).speed  # fmt: skip
        given.append(allowed)
        x += allowed * DT
    rises = np.diff(given)
    assert given[0] <= EffortConfig().accel * DT + 1e-12
    assert rises.max() <= EffortConfig().accel * DT + 1e-9
    assert given[-1] == pytest.approx(speed)  # 0.4 s to the full speed at 0.15 m/s^2


def test_a_hand_displaced_less_than_free_travel_keeps_ramping_to_break_a_catch():
    """The grasp's give moves the hand a centimetre while a catch still holds: that is no part moving, and the
    threshold must not fall to what the part 'needed' to move (it would never break the catch)."""
    effort, held = _pull(), np.array([0.01, 0.0, 0.0])  # 1 cm in, then nothing gives
    for k in range(480):  # 2 s pressed at the threshold
        threshold = effort.step(k * DT, DT, held, np.array([-effort.schedule.threshold, 0, 0]),
                                np.array([1.0, 0, 0]), 0.06, moving=True).threshold  # fmt: skip
    assert not effort.free
    assert threshold == pytest.approx(40.8)  # tight band: up to the ceiling


def test_the_ramps_end_and_the_speed_scale_with_the_parts_size():
    c = EffortConfig()
    assert c.explore_for(None) == c.explore == c.explore_for(c.reference_size)
    assert c.explore_for(0.1) < c.explore < c.explore_for(1.0) <= 1.5 * c.explore
    assert c.explore_for(1.0) >= 25.0  # a 1 m drawer's 23 N catch, behind a wide band
    assert c.speed_for(None) == c.speed_for(0.5) == 1.0
    assert c.speed_for(0.15) == pytest.approx(0.5) and c.speed_for(0.01) == c.small_speed
    assert c.rot_scale_for(None) == c.rot_scale_for(0.7) == 1.0  # a large part keeps the band's admittance
    assert c.rot_scale_for(c.reference_size / 2) == pytest.approx(4.0)  # 1 / size^2 below the reference


def test_the_hand_turns_with_the_estimate_only_as_far_as_its_band_is_trusted():
    c = EffortConfig()
    lo, hi = c.trusted_turn
    assert c.turn_for(0.5 * lo) == 1.0 and c.turn_for(2 * hi) == 0.0 and 0.0 < c.turn_for(0.5 * (lo + hi)) < 1.0
    wide = _Estimate()
    wide.band_covariance = np.eye(6)  # any direction: the prior before anything moved
    effort = PullEffort(c, wide, np.zeros(3), cap=40.8, need=None, closing=False, refused=0, compliance=0.01,
                        rot_compliance=0.1)  # fmt: skip
    assert effort.turn == 0.0
    sure = _Estimate()  # a re-solve with a tight band: the turn is commanded again
    assert effort.step(0.0, DT, np.zeros(3), np.zeros(3), np.array([1.0, 0, 0]), 0.06, True, sure).turn == 1.0


def test_part_size_is_the_points_widest_extent():
    rng = np.random.default_rng(0)
    front = np.column_stack([np.full(800, 1.0), rng.uniform(-0.2, 0.2, 800), rng.uniform(0.7, 0.9, 800)])
    assert part_size(front) == pytest.approx(0.4 * 0.96, rel=0.05)  # the 2nd-98th percentile range
    assert part_size(front[:10]) is None


@pytest.mark.slow
def test_the_adapted_pull_opens_a_light_drawer_with_far_less_than_the_fixed_pulls_peak_force():
    """A 0.2 m drawer of 0.05 kg that needs 0.4 N: the fixed threshold presses it against its stop at ~20 N, the
    adapted one follows what it needs (measured: 21.9 N fixed, 11.7 N adapted: the stop's impact)."""
    from dataclasses import replace

    from pipeline.control.controller import ControllerConfig
    from sim import objects
    from sim.trial import TrialConfig, run_trial

    model = objects.model(objects.resisting_object(0.2, "light", "drawer", 0))
    fixed = run_trial(model, 0, 0, config=replace(TrialConfig(base="mobile"),
                                                  controller=ControllerConfig(effort=None)))  # fmt: skip
    adapted = run_trial(model, 0, 0, config=TrialConfig(base="mobile"))  # the default adapts
    assert TrialConfig().controller.effort == EffortConfig()
    assert fixed.success and adapted.success
    assert adapted.result.max_force < 0.65 * fixed.result.max_force, (adapted.result.max_force,
                                                                       fixed.result.max_force)  # fmt: skip
