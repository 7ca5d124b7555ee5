"""The adapted threshold (pipeline.control.effort): gentle first, ramping to break what holds, following the need."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.control.effort import EffortConfig, EffortSchedule, direction_spread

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


@pytest.mark.slow
def test_the_adapted_pull_opens_a_light_drawer_with_far_less_than_the_fixed_pulls_peak_force():
    """A 0.2 m drawer of 0.05 kg that needs 0.4 N: the fixed threshold presses it against its stop at ~20 N, the
    adapted one follows what it needs (measured: 21.9 N fixed, 11.7 N adapted: the stop's impact)."""
    from dataclasses import replace

    from pipeline.control.controller import ControllerConfig
    from sim import objects
    from sim.trial import TrialConfig, run_trial

    model = objects.model(objects.resisting_object(0.2, "light", "drawer", 0))
    fixed = run_trial(model, 0, 0, config=TrialConfig(base="mobile"))
    adapted = run_trial(model, 0, 0, config=replace(TrialConfig(base="mobile"),
                                                    controller=ControllerConfig(effort=EffortConfig())))  # fmt: skip
    assert fixed.success and adapted.success
    assert adapted.result.max_force < 0.65 * fixed.result.max_force, (adapted.result.max_force,
                                                                       fixed.result.max_force)  # fmt: skip
