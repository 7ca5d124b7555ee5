"""The closed-loop controller in simulation: every door of the ambiguous cabinet opens from the drawer-like prior,
force and kinematics correct it, the estimate's uncertainty shrinks, a locked door fails by name within the force
limit. Trials take 5-15 s each, so the four doors run once per module."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.control.controller import ControllerConfig, Failure, TrialState
from pipeline.perception.prior import AffordancePrior, heuristic_prior, surface_normal
from sim import objects
from sim.trial import TrialConfig, run_trial

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cabinet_trials():
    cabinet = objects.ambiguous_cabinet()
    return {door: run_trial(cabinet, door, seed=3, config=TrialConfig(prior="heuristic")) for door in range(4)}


@pytest.mark.parametrize("door", range(4))
def test_each_cabinet_door_opens_from_the_heuristic_prior(cabinet_trials, door):
    outcome = cabinet_trials[door]
    result = outcome.result
    assert result.state is TrialState.SUCCEEDED, result.reason
    assert outcome.opened_fraction >= 0.9, f"{outcome.part_name} opened only {outcome.opened_fraction:.1%}"
    assert outcome.joint_type_correct, f"{outcome.part_name}: final estimate {result.estimate.joint_type}"
    assert outcome.axis_error_deg < 3.0
    assert result.max_force <= ControllerConfig().max_force
    # closed again afterwards: within 5 % of the range
    part = objects.ambiguous_cabinet().parts[door]
    assert outcome.closed_to < 0.05 * part.limits[1]


def test_vision_alone_says_drawer_and_the_sliding_door_needs_force(cabinet_trials):
    first = {door: trial.result.log[0] for door, trial in cabinet_trials.items()}
    assert all(record.joint_type == "prismatic" for record in first.values()), "the prior is a drawer-like pull"
    sliding = cabinet_trials[3].result
    assert sliding.force_factors >= 1
    assert cabinet_trials[2].result.force_factors == 0, "the drawer is what vision guessed: no force needed"
    hinged = cabinet_trials[0].result
    assert any(r.joint_type == "revolute" for r in hinged.log), "kinematics must turn the guess into a hinge"


def test_three_sigma_shrinks_as_measurements_arrive(cabinet_trials):
    for door in range(4):
        log = [r for r in cabinet_trials[door].result.log if r.state is TrialState.PULL]
        typed = [r for r in log if r.joint_type == log[-1].joint_type and r.kinematic_measurements > 0]
        early, late = typed[min(2, len(typed) - 1)], typed[-1]
        assert late.kinematic_measurements > early.kinematic_measurements + 20
        assert np.linalg.norm(late.twist_std) < 0.5 * np.linalg.norm(early.twist_std), (door, early, late)


@pytest.mark.parametrize("door", [1, 3])
def test_a_confidently_reversed_prior_is_corrected_by_force_and_kinematics(door):
    """The paper's claim: the prior says the door opens into the cabinet (or the slide runs the other way), with
    the network's smallest std. Blocked pulls become force factors, the arm tries the next likeliest direction, and
    once the part gives, kinematics find the truth."""
    from sim.adversarial import wrong_for

    cabinet = objects.ambiguous_cabinet()
    assert wrong_for(cabinet.parts[door], 0) == "reversed"
    outcome = run_trial(cabinet, door, seed=0, config=TrialConfig(prior="adversarial"))
    result = outcome.result
    first = result.log[0]
    assert outcome.true_twist_B is not None and first.twist @ outcome.true_twist_B < -0.5  # vision: backwards
    assert outcome.opened_fraction >= 0.9, result.reason
    assert result.force_factors >= 1 and outcome.axis_error_deg < 3.0
    assert result.max_force <= ControllerConfig().max_force


def test_locked_door_fails_by_name_within_the_force_limit():
    cabinet = objects.ambiguous_cabinet()
    locked = dataclasses.replace(cabinet.parts[0], limits=(0.0, 1e-4))
    spec = dataclasses.replace(cabinet, parts=[locked, *cabinet.parts[1:]])
    outcome = run_trial(spec, 0, seed=1)
    result = outcome.result
    assert result.state is TrialState.FAILED
    assert result.failure is Failure.NO_MOTION, result.reason
    assert result.force_factors == ControllerConfig().max_force_factors
    assert result.max_force <= ControllerConfig().max_force
    assert outcome.opened_fraction < 2.0  # of a 1e-4 rad range: it did not move


def test_a_microwave_door_beyond_one_grasp_opens_with_regrasps():
    """A microwave door swings its handle toward the robot through ~100 deg: the arm follows it only with re-grasps
    turned about the axis. The re-grasped trial still opens >= 90 % with the right axis (the measurements after a
    re-grasp are mapped into the first grasp frame) and within the force limit. Seed 1 of the family, not a
    held-out seed of bench.open_cabinet."""
    outcome = run_trial(objects.random_object(1, "microwave"), 0, seed=1)
    result = outcome.result
    assert result.regrasps >= 1
    assert outcome.opened_fraction >= 0.9, (outcome.opened_fraction, result.reason)
    assert outcome.joint_type_correct and outcome.axis_error_deg < 3.0
    assert result.max_force <= ControllerConfig().max_force
    with_one_grasp = run_trial(
        objects.random_object(1, "microwave"), 0, seed=1,
        config=dataclasses.replace(TrialConfig(), controller=ControllerConfig(max_regrasps=0)),
    )  # fmt: skip
    assert with_one_grasp.opened_fraction < 0.9  # the re-grasps are what opened it


def test_heuristic_prior_pulls_along_the_normal_with_a_larger_std_along_it():
    rng = np.random.default_rng(0)
    points = np.column_stack([np.full(50, 0.7), rng.uniform(-0.1, 0.1, 50), rng.uniform(0, 0.3, 50)])
    normal = surface_normal(points, toward_world=np.zeros(3))
    np.testing.assert_allclose(normal, [-1.0, 0, 0], atol=1e-9)
    prior = heuristic_prior(points, normal)
    np.testing.assert_allclose(
        prior.flow_world / np.linalg.norm(prior.flow_world, axis=1, keepdims=True), -np.eye(3)[[0] * 50]
    )
    assert np.all(prior.std_world[:, 0] > prior.std_world[:, 1])
    assert len(prior.subsample(10, rng).points_world) == 10


def test_bad_priors_are_rejected_with_the_reason():
    with pytest.raises(ValueError, match="std_world must be > 0"):
        AffordancePrior(np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="flow_world must be"):
        AffordancePrior(np.zeros((2, 3)), np.zeros((3, 3)), np.ones((2, 3)))
    with pytest.raises(ValueError, match="normal_world"):
        heuristic_prior(np.zeros((2, 3)), np.zeros(3))
