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
