"""The calibrated band (pipeline.estimation.band): the exact swap of the vision's information, the mixture of the
joint types, and, on the estimator, that the band holds the truth where the graph's marginal does not."""

import numpy as np
import pytest

from bench import synthetic
from pipeline.estimation import band
from pipeline.estimation.estimator import ArticulationEstimator

JOINTS = {j.name: j for j in synthetic.cabinet_joints()}


def _marginal(info: np.ndarray, n: int) -> np.ndarray:
    """Covariance of the first n variables of a Gaussian with information ``info``."""
    return np.linalg.inv(info)[:n, :n]


def test_scaling_the_vision_in_the_marginal_is_exact_for_a_linear_graph():
    """Screw variables (n = 3), the flow scale, and two other variables only "the rest" touches: the deflated
    marginal must equal the marginal of the graph rebuilt with each vision factor's information scaled."""
    rng = np.random.default_rng(5)
    n = 3
    J_rest = rng.normal(size=(20, n + 2))  # on the screw and two others (say theta_k), not on the scale
    rest = np.zeros((n + 3, n + 3))
    idx = [0, 1, 2, 4, 5]
    rest[np.ix_(idx, idx)] = J_rest.T @ J_rest
    vision = [(lambda J: J.T @ J)(rng.normal(size=(30, n + 1))) for _ in range(2)]
    prior = 16.0  # the log flow scale's prior information

    def joint(alphas):
        info = rest.copy()
        for a, v in zip(alphas, vision, strict=True):
            info[: n + 1, : n + 1] += a * v
        info[n, n] += prior
        return info

    alphas = [0.02, 0.5]
    got = band.deflated_marginal(_marginal(joint([1, 1]), n), vision, alphas, prior)
    np.testing.assert_allclose(got, _marginal(joint(alphas), n), rtol=1e-8, atol=1e-12)
    # counting the vision fully changes nothing
    full = _marginal(joint([1, 1]), n)
    np.testing.assert_allclose(band.deflated_marginal(full, vision, [1.0, 1.0], prior), full, rtol=1e-8)


def test_a_rival_covers_within_three_sigma_only_with_a_ninth_of_the_weight():
    xi = np.array([0.0, 0.0, 0.3, 0.0, 1.0, 0.0])  # a hinge
    rival = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])  # a drawer
    tight = np.eye(6) * 1e-6
    for weight, covered in ((0.12, True), (0.10, False)):
        std = np.sqrt(np.diag(band.mixture(xi, tight, [(weight, rival, tight)])))
        assert bool(np.all(np.abs(rival - xi) <= 3 * std)) is covered, weight
    np.testing.assert_allclose(band.mixture(xi, tight, [(0.0, rival, tight)]), tight)
    with pytest.raises(ValueError, match="sum to at most 1"):
        band.mixture(xi, tight, [(0.7, rival, tight), (0.6, rival, tight)])


def test_posterior_weights_follow_the_cost_difference():
    assert band.posterior_weight(10.0, 10.0) == pytest.approx(0.5)
    assert band.posterior_weight(12.0, 10.0) == pytest.approx(1 / (1 + np.e))
    assert band.posterior_weight(1e6, 0.0) < 1e-300  # no overflow


def test_the_floor_is_on_directions_and_points():
    f = band.floor_covariance([2, 3], direction_floor=0.01, point_floor=0.002)
    np.testing.assert_allclose(np.diag(f), [1e-4, 1e-4, 4e-6, 4e-6, 4e-6])


def _covers(estimate, truth, std) -> bool:
    return bool(np.all(np.abs(estimate.twist - truth) <= 3 * std + 1e-9))


def _lied_to(truth, liar, seed: int):
    """An estimator on ``truth``'s grasp given ``liar``'s flow on 500 panel points with a 1 cm std, and its rng."""
    rng = np.random.default_rng(seed)
    pts = synthetic.panel_points(truth.T_world_base[:3, 3], np.array([1.0, 0, 0]), 0.3, 500, rng)
    est = ArticulationEstimator(truth.T_world_base)
    est.add_affordance(pts, liar.flow(pts) + rng.normal(0, 0.001, pts.shape), np.full(pts.shape, 0.01))
    return est, rng


def test_a_confident_wrong_prior_is_not_covered_by_the_marginal_but_by_the_band():
    """Vision shows a hinge's flow on 500 points with a small std; the truth is a drawer. The graph's marginal
    counts the 500 points as independent and excludes the drawer; the band, counting the prediction as a few
    points and mixing in the prismatic hypothesis, holds it. After 5 cm of the drawer's true motion both the
    estimate and its band are right, and the band is narrow again."""
    drawer = JOINTS["drawer"]
    est, rng = _lied_to(drawer, JOINTS["left-hinged door"], seed=2)
    first = est.solve()
    assert first.joint_type == "revolute"
    assert not _covers(first, drawer.twist_B, first.twist_std)
    assert _covers(first, drawer.twist_B, first.band_std)
    assert np.all(first.band_std >= first.twist_std - 1e-12)
    for T in drawer.measurements(np.linspace(0, 0.05, 26), rng):
        est.add_kinematic(T)
        last = est.solve()
    assert last.joint_type == "prismatic"
    assert _covers(last, drawer.twist_B, last.band_std)
    assert 3 * last.band_std.max() < 0.05  # decided: the hinge no longer widens it


def test_a_hinge_seen_on_the_wrong_side_is_inside_the_band_until_the_motion_shows_the_side():
    """Vision shows the right-hinged door's flow; the truth is its mirror, the left-hinged door (the same motion
    at the handle, turning the other way). The band's mirrored-hinge component holds the truth, the marginal does
    not; after 10 deg of the true motion the estimate has the right side and its band is narrow."""
    left = JOINTS["left-hinged door"]
    est, rng = _lied_to(left, JOINTS["right-hinged door"], seed=4)
    first = est.solve()
    assert first.joint_type == "revolute" and first.twist[3:] @ left.twist_B[3:] < -0.9  # the wrong side
    assert not _covers(first, left.twist_B, first.twist_std)
    assert _covers(first, left.twist_B, first.band_std)
    for T in left.measurements(np.linspace(0, np.deg2rad(10), 21), rng):
        est.add_kinematic(T)
        last = est.solve()
    assert last.twist[3:] @ left.twist_B[3:] > 0.99
    assert _covers(last, left.twist_B, last.band_std)
    assert 3 * last.band_std.max() < 0.05


def test_the_slack_angle_falls_with_the_travel_and_is_capped():
    assert band.slack_angle(0.0, 5e-4, 0.3) == 0.0  # no motion: no kinematics to doubt
    assert band.slack_angle(0.005, 5e-4, 0.3) == pytest.approx(0.1)
    assert band.slack_angle(0.1, 5e-4, 0.3) == pytest.approx(0.005)
    assert band.slack_angle(1e-4, 5e-4, 0.3) == 0.3


def test_a_likely_rival_does_not_shrink_the_chosen_twists_own_spread():
    """A rival at weight 0.9 that agrees with the chosen twist in v_z: the chosen one's own v_z spread stays."""
    xi = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # a slide
    rival = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 1.0])  # a hinge with the same motion at the grasp
    own = np.diag([1e-4, 1e-4, 0.01, 0, 0, 0])
    mixed = band.mixture(xi, own, [(0.9, rival, np.eye(6) * 1e-6)])
    assert mixed[2, 2] >= own[2, 2]
    assert mixed[5, 5] == pytest.approx(0.9 * (1 + 1e-6))


def test_a_slide_read_from_a_drifting_hand_stays_inside_the_band():
    """The sliding door: vision says "slide" but tilted 10 deg, and the hand moves 6 mm while wandering 0.7 mm
    sideways (the compliant grasp, as measured on the cabinet). The estimate keeps most of the vision's tilt (6 mm
    of kinematics do not yet overrule 500 points); the band's grasp-slack term (band_grasp_slack / travel: the
    kinematics cannot tell the direction better than that yet) holds the truth, and without it the band does not.
    (The rival hypotheses are left out, band_min_weight near 1, so the chosen slide's own spread is tested.)"""
    from dataclasses import replace

    from pipeline.estimation.estimator import EstimatorConfig

    truth = JOINTS["sliding door"]
    v = truth.twist_B[:3]
    side = np.cross(v, [0.0, 0.0, 1.0]) if abs(v[2]) < 0.9 else np.cross(v, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    tilted = synthetic.SyntheticJoint(truth.T_world_base, np.r_[np.cos(0.17) * v + np.sin(0.17) * side, 0, 0, 0])
    thetas = np.linspace(0.0, 0.006, 25)  # at the control rate
    drift = 0.0007 * (thetas / thetas[-1]) ** 0.5  # [m] sideways, in B, growing fast then settling
    results = {}
    for slack in (EstimatorConfig().band_grasp_slack, 1e-9):
        config = replace(EstimatorConfig(), band_grasp_slack=slack, band_min_weight=0.999)
        est = ArticulationEstimator(truth.T_world_base, config)
        rng = np.random.default_rng(6)
        pts = synthetic.panel_points(truth.T_world_base[:3, 3], np.array([1.0, 0, 0]), 0.3, 500, rng)
        est.add_affordance(pts, tilted.flow(pts) + rng.normal(0, 0.001, pts.shape), np.full(pts.shape, 0.005))
        est.solve()
        for th, d in zip(thetas, drift, strict=True):
            T = truth.T_world_ee(th)
            T[:3, 3] += truth.T_world_base[:3, :3] @ (d * np.cross(side, v))
            est.add_kinematic(T)
            last = est.solve()
        results[slack] = last
    with_slack, without = results.values()
    assert with_slack.joint_type == "prismatic"
    assert _covers(with_slack, truth.twist_B, with_slack.band_std)
    assert not _covers(without, truth.twist_B, without.band_std)
