"""The deliberately wrong prior (sim.adversarial) and the 3-sigma band check (sim.trial.band_of): both are what the
recovery and calibration figures are measured with, so each must be wrong / right exactly as it says."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import screw
from sim import objects
from sim.adversarial import WRONGS, adversarial_prior, wrong_for, wrong_twist_world
from sim.world import WorldConfig


@pytest.fixture(scope="module")
def cabinet():
    return objects.model(objects.ambiguous_cabinet())


def _front(part, T_world_O):
    """Points (N, 3) on the part's front and its grasp point, world frame."""
    points_O = part.surface_points_O
    outward = (points_O - part.grasp_O) @ part.normal_O
    front = points_O[outward > np.percentile(outward, 70)]
    to_world = lambda p: p @ T_world_O[:3, :3].T + T_world_O[:3, 3]  # noqa: E731
    return to_world(front), to_world(part.grasp_O[None])[0]


def _hand_direction(xi, grasp):
    u = screw.velocity_at(xi, grasp[None])[0]
    return u / np.linalg.norm(u)


@pytest.mark.parametrize("door", range(4))
def test_every_variant_is_wrong_and_pulls_the_hand_elsewhere(cabinet, door):
    part = cabinet.parts[door]
    T_world_O = WorldConfig().T_world_object
    points, grasp = _front(part, T_world_O)
    truth = screw.adjoint(T_world_O) @ part.twist_O()
    for wrong in WRONGS[part.joint_type]:
        xi = wrong_twist_world(part, T_world_O, points, grasp, wrong)
        assert np.linalg.norm(xi - truth) > 0.5, wrong  # not the truth
        cos = float(_hand_direction(xi, grasp) @ _hand_direction(truth, grasp))
        if wrong == "reversed":
            np.testing.assert_allclose(xi, -truth)
        elif part.joint_type == "prismatic" and wrong == "other_type" and door == 2:
            # a drawer given as a door hinged on its front's edge starts the same way; the type is what is wrong
            assert xi[3:].any() and cos > 0.9
        elif wrong == "other_side":  # the hinge moved across the part, still opening outward at the grasp
            n = T_world_O[:3, :3] @ part.normal_O
            assert _hand_direction(xi, grasp) @ n > 0.5
            q_true, q_wrong = np.cross(truth[3:], truth[:3]), np.cross(xi[3:], xi[:3])  # axis points
            assert np.linalg.norm(q_true - q_wrong) > 0.2
        else:
            assert cos < 0.75, (wrong, cos)  # the first pull is at least 40 degrees off the truth
    prior = adversarial_prior(part, T_world_O, points, grasp, wrong_for(part, 1), std=0.02)
    assert prior.std_world.min() == prior.std_world.max() == 0.02 and len(prior.points_world) == len(points)


def test_the_seed_cycles_through_the_variants(cabinet):
    hinge, slide = cabinet.parts[0], cabinet.parts[3]
    assert [wrong_for(hinge, s) for s in range(3)] == list(WRONGS["revolute"])
    assert [wrong_for(slide, s) for s in range(4)] == [*WRONGS["prismatic"], "reversed"]


def test_a_band_covers_the_truth_only_within_three_sigma():
    from sim.trial import band_of

    class Record:
        twist = np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0])
        band_std = np.array([0.1, 0.01, 0.1, 0.0, 0.0, 0.0])
        twist_std = 0.1 * band_std  # the marginal, narrower: read only with marginal=True

    assert band_of(Record, np.array([0.25, 1.0, -0.25, 0, 0, 0])).covered  # within 0.3 on x and z
    assert not band_of(Record, np.array([0.35, 0.94, 0.0, 0, 0, 0])).covered  # x off by 3.5 sigma
    assert not band_of(Record, np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.1])).covered  # revolute truth: omega fixed at 0
    assert band_of(Record, np.zeros(6)).halfwidth == pytest.approx(0.3)
    assert band_of(Record, np.array([0.35, 1.0, 0.0, 0, 0, 0])).z == pytest.approx(3.5)
    assert band_of(Record, np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.1])).z == np.inf
    assert not band_of(Record, np.array([0.25, 1.0, -0.25, 0, 0, 0]), marginal=True).covered
