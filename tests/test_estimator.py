"""Behaviour of the articulation estimator: convergence, force, joint type, marginals, bad input."""

import numpy as np
import pytest

from bench import synthetic
from pipeline import screw
from pipeline.estimation.estimator import ArticulationEstimator

JOINTS = {j.name: j for j in synthetic.cabinet_joints()}


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def assert_matches(estimate, joint: synthetic.SyntheticJoint, max_angle_deg=2.0, max_point_err=0.01):
    assert estimate.joint_type == joint.joint_type
    assert angle_deg(estimate.axis_direction_world, joint.axis_direction_world) < max_angle_deg
    if joint.joint_type == "revolute":
        # the estimate's axis point is the one nearest the grasp; compare distances between the two lines
        d = joint.axis_direction_world
        offset = estimate.axis_point_world - joint.axis_point_world
        assert np.linalg.norm(offset - (offset @ d) * d) < max_point_err


def wrong_affordance(joint: synthetic.SyntheticJoint, rng, n=300):
    """A confidently wrong vision prior: the flow of a different joint (a drawer for doors, a hinge otherwise)."""
    liar = JOINTS["drawer"] if joint.joint_type == "revolute" else JOINTS["left-hinged door"]
    pts = synthetic.panel_points(joint.T_world_base[:3, 3], np.array([1.0, 0, 0]), 0.3, n, rng)
    return pts, liar.flow(pts) + rng.normal(0, 0.002, (n, 3)), np.full((n, 3), 0.02)


@pytest.mark.parametrize("name", list(JOINTS))
def test_kinematics_correct_a_wrong_vision_prior_online(name):
    """Vision says the wrong joint; noisy kinematics (0.3 mm, 0.1 deg) arriving one by one fix it."""
    joint = JOINTS[name]
    rng = np.random.default_rng(7)
    est = ArticulationEstimator(joint.T_world_base)
    est.add_affordance(*wrong_affordance(joint, rng))
    first = est.solve()
    assert (
        first.joint_type != joint.joint_type or angle_deg(first.axis_direction_world, joint.axis_direction_world) > 30
    )
    span = np.deg2rad(20) if joint.joint_type == "revolute" else 0.1
    for T in joint.measurements(np.linspace(0, span, 41), rng):
        est.add_kinematic(T)
        estimate = est.solve()
    assert_matches(estimate, joint)
    assert estimate.theta.shape == (41,)
    assert estimate.theta[-1] == pytest.approx(span, rel=0.05)


@pytest.mark.parametrize("name", list(JOINTS))
def test_converges_from_a_poor_initial_twist(name):
    """A perpendicular initial guess and kinematics alone; also checks the first-found sign of the motion."""
    joint = JOINTS[name]
    rng = np.random.default_rng(3)
    poor = np.roll(joint.twist_B, 1) + 0.3  # some other, unrelated twist
    est = ArticulationEstimator(joint.T_world_base, initial_twist=poor)
    span = np.deg2rad(15) if joint.joint_type == "revolute" else 0.08
    for T in joint.measurements(np.linspace(0, span, 16), rng):
        est.add_kinematic(T)
    estimate = est.solve()
    assert_matches(estimate, joint)
    v = estimate.velocity_world(joint.T_world_base[:3, 3][None])[0]
    v_true = joint.T_world_base[:3, :3] @ screw.velocity_at(joint.twist_B, np.zeros((1, 3)))[0]
    assert angle_deg(v, v_true) < 2.0


@pytest.mark.parametrize("name", list(JOINTS))
def test_true_vision_alone_gives_the_joint(name):
    joint = JOINTS[name]
    rng = np.random.default_rng(11)
    pts = synthetic.panel_points(joint.T_world_base[:3, 3], np.array([1.0, 0, 0]), 0.3, 500, rng)
    est = ArticulationEstimator(joint.T_world_base)
    est.add_affordance(pts, joint.flow(pts) + rng.normal(0, 0.001, pts.shape), np.full(pts.shape, 0.005))
    assert_matches(est.solve(), joint)


def test_incremental_updates_agree_with_a_fresh_batch_solve():
    joint = JOINTS["right-hinged door"]
    rng = np.random.default_rng(5)
    measurements = joint.measurements(np.deg2rad(np.linspace(0, 12, 23)), rng)
    online = ArticulationEstimator(joint.T_world_base)
    for T in measurements:
        online.add_kinematic(T)
        e_online = online.solve()
    batch = ArticulationEstimator(joint.T_world_base)
    for T in measurements:
        batch.add_kinematic(T)
    e_batch = batch.solve()
    assert angle_deg(e_online.axis_direction_world, e_batch.axis_direction_world) < 0.2
    np.testing.assert_allclose(e_online.theta, e_batch.theta, atol=2e-3)


def sliding_door_vision(rng, lateral: float, n=400):
    """Flow that looks like a drawer pull (-x), tilted a little laterally (+y for lateral > 0), with the largest
    std along the pull axis, as a network unsure of a closed sliding door would predict."""
    joint = JOINTS["sliding door"]
    pts = synthetic.panel_points(joint.T_world_base[:3, 3], np.array([1.0, 0, 0]), 0.3, n, rng)
    direction = np.array([-1.0, lateral, 0.0])
    flow = np.tile(0.05 * direction / np.linalg.norm(direction), (n, 1)) + rng.normal(0, 0.002, (n, 3))
    std = np.tile([0.05, 0.02, 0.005], (n, 1))
    return joint, pts, flow, std


def test_force_turns_a_pull_guess_into_the_sliding_door():
    """The paper's force scenario: pulling is blocked (reaction +x), one force factor makes it a lateral slide."""
    joint, pts, flow, std = sliding_door_vision(np.random.default_rng(0), lateral=0.15)
    est = ArticulationEstimator(joint.T_world_base)
    est.add_affordance(pts, flow, std)
    before = est.solve()
    assert before.joint_type == "prismatic" and angle_deg(before.axis_direction_world, [-1, 0, 0]) < 15
    est.add_force(np.array([25.0, 0.0, 0.0]))  # the door pushes back on the hand as it is pulled toward -x
    after = est.solve()
    assert after.joint_type == "prismatic"
    assert angle_deg(after.axis_direction_world, joint.axis_direction_world) < 10


def test_one_sided_force_flips_a_wrong_lateral_guess():
    """docs/architecture.md's hard case: the first lateral guess (-y) is blocked by the closed end of the door. A
    one-sided force factor says only "not toward -y" and the estimate flips to +y; a plane constraint would remove y."""
    joint, pts, flow, std = sliding_door_vision(np.random.default_rng(1), lateral=-0.15)
    est = ArticulationEstimator(joint.T_world_base)
    est.add_affordance(pts, flow, std)
    est.add_force(np.array([25.0, 0.0, 0.0]))  # pull and push along x both blocked: a plane
    wrong = est.solve()
    assert angle_deg(wrong.axis_direction_world, [0, -1, 0]) < 10
    est.add_force(np.array([0.0, 20.0, 0.0]), one_sided=True)  # tried -y: the door pushes back toward +y
    flipped = est.solve()
    assert flipped.joint_type == "prismatic"
    assert angle_deg(flipped.axis_direction_world, joint.axis_direction_world) < 10


def test_prismatic_motion_is_not_called_revolute_even_at_small_motion():
    rng = np.random.default_rng(2)
    for _ in range(5):
        joint = synthetic.random_prismatic(rng)
        est = ArticulationEstimator(joint.T_world_base)
        for T in joint.measurements(np.arange(0, 0.0305, 0.001), rng):
            est.add_kinematic(T)
            assert est.solve().joint_type == "prismatic"


def test_marginals_exist_in_every_state():
    joint = JOINTS["left-hinged door"]
    rng = np.random.default_rng(4)
    est = ArticulationEstimator(joint.T_world_base)
    est.add_kinematic(joint.T_world_base)  # grasped, nothing moved: the twist is not observable yet
    for e in [est.solve()]:
        assert np.all(np.isfinite(e.twist_std))
    pts, flow, std = wrong_affordance(joint, rng, 50)
    est.add_affordance(pts, flow, std)
    e = est.solve()
    assert np.all(np.isfinite(e.twist_std)) and e.twist_covariance.shape == (6, 6)
    for T in joint.measurements(np.deg2rad(np.linspace(0.5, 10, 20)), rng):
        est.add_kinematic(T)
        e = est.solve()
        assert np.all(np.isfinite(e.twist_std))
    assert e.joint_type == "revolute"
    assert e.twist_std[3:].max() < np.deg2rad(2)  # the axis is pinned down by 10 degrees of motion


def test_uncertainty_shrinks_as_the_part_moves():
    joint = JOINTS["right-hinged door"]
    rng = np.random.default_rng(6)
    est = ArticulationEstimator(joint.T_world_base)
    stds = []
    for i, T in enumerate(joint.measurements(np.deg2rad(np.linspace(0, 20, 41)), rng)):
        est.add_kinematic(T)
        if i in (10, 40):
            stds.append(est.solve().twist_std)
    assert np.all(stds[1][3:] < stds[0][3:])


BAD_CALLS = {
    "add_kinematic NaN": lambda est: est.add_kinematic(np.full((4, 4), np.nan)),
    "add_kinematic not rigid": lambda est: est.add_kinematic(np.diag([2.0, 1, 1, 1])),
    "add_kinematic shape": lambda est: est.add_kinematic(np.eye(3)),
    "add_affordance zero std": lambda est: est.add_affordance(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3))),
    "add_affordance shape": lambda est: est.add_affordance(np.zeros((3, 2)), np.zeros((3, 2)), np.ones((3, 2))),
    "add_affordance mismatch": lambda est: est.add_affordance(np.zeros((3, 3)), np.zeros((4, 3)), np.ones((3, 3))),
    "add_affordance inf": lambda est: est.add_affordance(np.full((3, 3), np.inf), np.zeros((3, 3)), np.ones((3, 3))),
    "add_force NaN": lambda est: est.add_force(np.array([np.nan, 0.0, 0.0])),
    "add_force zero": lambda est: est.add_force(np.zeros(3)),
    "add_force shape": lambda est: est.add_force(np.zeros(2)),
}


@pytest.mark.parametrize("call", list(BAD_CALLS))
def test_bad_input_is_rejected_and_loses_nothing(call):
    joint = JOINTS["drawer"]
    rng = np.random.default_rng(8)
    est = ArticulationEstimator(joint.T_world_base)
    for T in joint.measurements(np.linspace(0, 0.05, 11), rng):
        est.add_kinematic(T)
    before = est.solve()
    with pytest.raises(ValueError):
        BAD_CALLS[call](est)
    after = est.solve()
    assert est.num_kinematic == 11
    np.testing.assert_allclose(after.twist, before.twist, atol=1e-9)


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="T_world_base"):
        ArticulationEstimator(np.eye(3))
    with pytest.raises(ValueError, match="initial_twist"):
        ArticulationEstimator(np.eye(4), initial_twist=np.zeros(6))
    with pytest.raises(RuntimeError, match="add_affordance or add_kinematic"):
        ArticulationEstimator(np.eye(4)).solve()


def test_closed_form_f_critical_matches_scipy():
    from scipy.stats import f

    from pipeline.estimation.estimator import _f_critical

    for dof in (1, 3, 10, 100, 5000):
        for alpha in (0.05, 0.01, 1e-4):
            assert _f_critical(alpha, dof) == pytest.approx(f.ppf(1 - alpha, 2, dof), rel=1e-9)


def test_profile_cost_paths_agree():
    """The scalar path (the last <= 4 measurements) and the batched path of the kinematic cost agree."""
    joint = JOINTS["top-hinged flap"]
    est = ArticulationEstimator(joint.T_world_base)
    for T in joint.measurements(np.deg2rad(np.linspace(0, 10, 9)), np.random.default_rng(9)):
        est.add_kinematic(T)
    xi = screw.to_gtsam_order(joint.twist_B) * 1.01
    all_nine = est._scoring.kinematic_cost(xi)  # batched
    last_four = est._scoring.kinematic_cost(xi, 5)  # scalar
    first_five = all_nine - last_four
    assert last_four > 0 and first_five > 0
    # batched over the first five alone must equal the difference: rebuild an estimator with only those
    est5 = ArticulationEstimator(joint.T_world_base)
    for T in est._T_world_ee[:5]:
        est5.add_kinematic(T)
    assert est5._scoring.kinematic_cost(xi) == pytest.approx(first_five, rel=1e-9)
    expected = est._scoring.kinematic_cost(xi, 1) - last_four
    assert est5._scoring.kinematic_cost(xi, 1) == pytest.approx(expected, rel=1e-9)


def test_online_updates_reuse_the_solver():
    """After the first kinematic updates, a new measurement goes into the same iSAM2 instance (no batch re-solve)
    unless K reaches a power of two and the kinematic fit beats the current solution."""
    joint = JOINTS["left-hinged door"]
    est = ArticulationEstimator(joint.T_world_base)
    measurements = joint.measurements(np.deg2rad(np.linspace(0, 10, 12)), np.random.default_rng(12))
    for T in measurements[:5]:
        est.add_kinematic(T)
        est.solve()
    solvers = {name: hyp.isam for name, hyp in est._hypotheses.items()}
    assert solvers["revolute"] is not None
    for T in measurements[5:7]:  # K = 6, 7: no power of two
        est.add_kinematic(T)
        est.solve()
    assert est._hypotheses["revolute"].isam is solvers["revolute"]


def test_estimate_predicts_the_part_pose_along_the_motion():
    """T_world_part(theta) of a converged estimate is where the grasped part will be (for the controller)."""
    joint = JOINTS["bottom-hinged oven door"]
    est = ArticulationEstimator(joint.T_world_base)
    for T in joint.measurements(np.deg2rad(np.linspace(0, 10, 21)), np.random.default_rng(13)):
        est.add_kinematic(T)
    e = est.solve()
    for theta in np.deg2rad([20.0, 45.0, 80.0]):  # extrapolated well past the observed 10 deg
        predicted, true = e.T_world_part(theta), joint.T_world_ee(theta)
        assert np.linalg.norm(predicted[:3, 3] - true[:3, 3]) < 0.01


def test_a_rival_flow_starts_a_solve_and_travels_with_the_journal():
    """The flow network's other modes reach the estimator as rivals: not factors (the vision-only estimate follows
    the likeliest flow), but starts of the batch solve (the rival's screw fit is among the guesses); with the arm's
    first few degrees of a hinge the estimate is the rival's hinge. An EstimatorJournal records them and a replay
    gives the same estimate; malformed rivals are refused with their shape."""
    from pipeline.estimation.journal import EstimatorJournal, _apply

    hinge = JOINTS["left-hinged door"]
    rng = np.random.default_rng(4)
    pts = synthetic.panel_points(hinge.T_world_base[:3, 3], np.array([1.0, 0, 0]), 0.3, 300, rng)
    pull = JOINTS["drawer"].flow(pts)
    rival = hinge.flow(pts)[None]
    std = np.sqrt(0.5 * 0.02**2 + 0.5 * (rival[0] - pull) ** 2 + 0.02**2)  # the spread of two modes about the pull
    plain, with_rival = ArticulationEstimator(hinge.T_world_base), ArticulationEstimator(hinge.T_world_base)
    plain.add_affordance(pts, pull, std)
    with_rival.add_affordance(pts, pull, std, rival)
    assert len(with_rival._shared_guesses()) == len(plain._shared_guesses()) + 2
    assert with_rival.solve().joint_type == plain.solve().joint_type == "prismatic"  # vision alone: the pull
    for T in hinge.measurements(np.linspace(0, np.deg2rad(6), 7), rng):
        with_rival.add_kinematic(T)
    assert_matches(with_rival.solve(), hinge, max_angle_deg=5.0, max_point_err=0.03)
    with pytest.raises(ValueError, match="rival_flows_world"):
        plain.add_affordance(pts, pull, std, rival[:, :10])

    journal = EstimatorJournal(hinge.T_world_base)
    journal.add_affordance(pts, pull, std, rival)
    kind, fields = journal._inputs[0]
    assert kind == "affordance" and fields["rivals"].shape == (1, 300, 3)
    again = ArticulationEstimator(hinge.T_world_base)
    _apply(again, "affordance", {**fields, "rivals": fields["rivals"].tolist()})  # as an episode's JSON gives it
    np.testing.assert_allclose(again.solve().twist, journal.solve().twist, atol=1e-9)
