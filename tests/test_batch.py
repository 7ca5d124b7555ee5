"""The numpy batch solve (pipeline.estimation.batch) against GTSAM: its SE(3) maps, its Levenberg-Marquardt step by
step, its marginals, and whole estimates from both paths (EstimatorConfig.numpy_batch) to 1e-6."""

import gtsam
import numpy as np
import pytest

from bench import synthetic
from pipeline import screw
from pipeline.estimation import batch, pose3
from pipeline.estimation.estimator import ArticulationEstimator, EstimatorConfig

JOINTS = {j.name: j for j in synthetic.cabinet_joints()}


def rel(a, b) -> float:
    """Largest difference relative to the largest entry of the reference ``b``."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape
    if b.size == 0:
        return 0.0
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def trajectory(kind: str, seed: int, K: int = 100):
    """A random joint and K noisy measurements every 0.1 deg or 1 mm (0.3 mm, 0.1 deg noise), as bench.estimator."""
    rng = np.random.default_rng(seed)
    joint = synthetic.random_revolute(rng) if kind == "revolute" else synthetic.random_prismatic(rng)
    step = np.deg2rad(0.1) if kind == "revolute" else 1e-3
    return joint, joint.measurements(step * np.arange(K), rng)


def estimators(joint, measurements, **numpy_config):
    """The same measurements in a numpy-batch and a GTSAM-batch estimator (``numpy_config``: more settings of the
    former)."""
    out = []
    for config in (EstimatorConfig(**numpy_config), EstimatorConfig(numpy_batch=False)):
        est = ArticulationEstimator(joint.T_world_base, config=config)
        for T in measurements:
            est.add_kinematic(T)
        out.append(est)
    return out


def assert_same_estimate(a, b, tol=1e-6):
    assert a.joint_type == b.joint_type
    assert rel(a.twist, b.twist) < tol
    assert rel(a.theta, b.theta) < tol
    assert rel(a.twist_covariance, b.twist_covariance) < tol
    assert rel(a.band_covariance, b.band_covariance) < tol
    assert a.hypothesis_costs.keys() == b.hypothesis_costs.keys()
    for name, cost in b.hypothesis_costs.items():
        assert a.hypothesis_costs[name] == pytest.approx(cost, rel=tol)


# ------------------------------------------------------------------------------------------------ SE(3) maps
@pytest.mark.parametrize("scale", [1.0, 0.3, 1e-2, 1e-3, 1e-6, 0.0])
def test_se3_maps_match_gtsam(scale, rng):
    x = rng.normal(size=(40, 6))
    x[:, :3] *= scale
    T = pose3.expmap(x)
    H = pose3.expmap_derivative(x)
    for k in range(len(x)):
        H_ref = np.zeros((6, 6), order="F")
        pose = gtsam.Pose3.Expmap(x[k], H_ref)
        np.testing.assert_allclose(T[k], pose.matrix(), atol=1e-13)
        np.testing.assert_allclose(H[k], H_ref, atol=1e-11)  # GTSAM's own closed form cancels near 1e-2 rad
    L = pose3.logmap(T)
    J = pose3.logmap_derivative(L)
    Ad = pose3.adjoint(T)
    for k in range(len(x)):
        pose = gtsam.Pose3(T[k])
        np.testing.assert_allclose(L[k], gtsam.Pose3.Logmap(pose), atol=1e-12)
        np.testing.assert_allclose(J[k], gtsam.Pose3.LogmapDerivative(pose), atol=1e-11)
        np.testing.assert_allclose(Ad[k], pose.AdjointMap(), atol=1e-13)
    np.testing.assert_allclose(screw.inverse_transform(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    xi = rng.normal(size=6)
    xi[:3] *= scale
    theta = np.concatenate([np.linspace(-1, 2, 30), [0.0]])
    E, H_along = pose3.expmap_along(xi, theta)
    np.testing.assert_allclose(E, pose3.expmap(theta[:, None] * xi), atol=1e-13)
    np.testing.assert_allclose(pose3.expmap_along(xi, theta, derivative=False)[0], E, atol=1e-13)
    np.testing.assert_allclose(H_along, pose3.expmap_derivative(theta[:, None] * xi), atol=1e-13)


@pytest.mark.parametrize("scale", [1.0, 0.3, 1e-2, 1e-3, 0.0])
def test_factored_maps_match_gtsam(scale, rng):
    """The linearisation's shortcuts: Ad(T^-1) without the inverse, Jr(theta_k xi) in factored form (both the
    Taylor and the closed-form branch), Jr^-1 from the ad series with the closed form on the rows above 1e-2 rad."""
    x = rng.normal(size=(40, 6))
    x[:, :3] *= scale
    T = pose3.expmap(x)
    for k in range(len(x)):
        np.testing.assert_allclose(pose3.adjoint_inverse(T)[k], gtsam.Pose3(T[k]).inverse().AdjointMap(), atol=1e-13)
    xi = rng.normal(size=6)
    xi[:3] *= scale
    for theta in (np.linspace(-0.3, 0.4, 30), np.linspace(-1.0, 2.0, 30)):
        coefficients, basis = pose3.right_jacobian_along(xi, theta)
        factored = np.eye(6) + np.einsum("kj,jab->kab", coefficients, basis)
        np.testing.assert_allclose(factored, pose3.expmap_derivative(theta[:, None] * xi), atol=1e-13)
    mixed = np.concatenate([x, 1e-3 * x])  # rows above and below the series bound in one call
    J = pose3.logmap_derivative(mixed)
    for k in range(len(mixed)):
        np.testing.assert_allclose(J[k], gtsam.Pose3.LogmapDerivative(gtsam.Pose3.Expmap(mixed[k])), atol=1e-11)


def test_start_at_the_prior_means_is_the_general_path():
    """A state whose A(k), B(k) are the priors' means (every start) takes the shortcut of zero prior residuals and
    weight Jacobians; the same state as copies (the general path) gives the same error and system."""
    problem, start, _, _ = problem_and_start("revolute", seed=2)
    copy = batch.BatchState(start.screw, start.theta, start.T_world_A.copy(), start.T_world_B.copy())
    assert problem._at_prior_means(start) and not problem._at_prior_means(copy)
    assert problem.error(start) == pytest.approx(problem.error(copy), rel=1e-12)
    a, b = problem.linearize(start), problem.linearize(copy)
    for name in ("H_yy", "H_ys", "H_ss", "g_y", "g_s"):
        assert rel(getattr(a, name), getattr(b, name)) < 1e-11, name


def test_logmap_near_pi_matches_gtsam(rng):
    x = rng.normal(size=(5, 6))
    x[:, :3] *= (np.pi - 1e-5) / np.linalg.norm(x[:, :3], axis=1, keepdims=True)
    T = pose3.expmap(x)
    for k, xi in enumerate(pose3.logmap(T)):
        np.testing.assert_allclose(xi, gtsam.Pose3.Logmap(gtsam.Pose3(T[k])), atol=1e-8)


# ------------------------------------------------------------------------------------------------ one problem
def problem_and_start(kind: str, seed: int, K: int = 30):
    """The revolute or prismatic hypothesis' graph of K measurements as a BatchProblem, its start (the estimator's
    kinematic guess), and the same as GTSAM graph and Values."""
    joint, measurements = trajectory(kind, seed, K)
    est = ArticulationEstimator(joint.T_world_base, config=EstimatorConfig(numpy_batch=False))
    for T in measurements:
        est.add_kinematic(T)
    hyp = est._hypotheses[kind]
    xi0, log_scale = est._candidates(hyp, est._shared_guesses())[0]
    kinematics = est._kinematic_data()
    problem = batch.BatchProblem(hyp.model, hyp.screw_graph, list(hyp.model.keys), kinematics)
    screw_values = gtsam.Values()
    hyp.model.insert(screw_values, xi0)
    theta = est._thetas_for(xi0)
    start = batch.BatchState(
        screw_values, theta, kinematics.T_world_A, np.broadcast_to(joint.T_world_base, kinematics.T_world_A.shape)
    )
    values = est._base_values()
    hyp.model.insert(values, xi0)
    for k, th in enumerate(theta):
        values.insert(gtsam.symbol("q", k), np.array([th]))
    return problem, start, hyp.graph, values


@pytest.mark.parametrize("kind", ["revolute", "prismatic"])
def test_levenberg_marquardt_follows_gtsam_step_by_step(kind):
    """The same errors and damping after every iteration, from the same start, on the same graph."""
    problem, start, graph, values = problem_and_start(kind, seed=4)
    params = gtsam.LevenbergMarquardtParams()
    params.setlambdaUpperBound(1e10)
    params.setDiagonalDamping(True)
    reference = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    ours = batch.LevenbergMarquardt(problem, start, batch.LMParams(lambda_upper_bound=1e10))
    assert ours.error() == pytest.approx(reference.error(), rel=1e-12)
    for _ in range(6):
        reference.iterate()
        ours.iterate()
        assert ours.error() == pytest.approx(reference.error(), rel=1e-9)
        assert ours.lam == pytest.approx(reference.lambda_(), rel=1e-12)
    solution = reference.values()
    np.testing.assert_allclose(ours.state.theta, gtsam.utilities.extractVectors(solution, "q").reshape(-1), atol=1e-9)
    for k in (0, len(ours.state.theta) - 1):
        np.testing.assert_allclose(ours.state.T_world_A[k], solution.atPose3(gtsam.symbol("a", k)).matrix(), atol=1e-9)
        np.testing.assert_allclose(ours.state.T_world_B[k], solution.atPose3(gtsam.symbol("b", k)).matrix(), atol=1e-9)


@pytest.mark.parametrize("damping", [0.0, 1e-5, 1e-1, 1e3])
def test_linearized_cost_change_without_the_hessian(damping):
    """The cost change from the damped normal equations equals the explicit ``-(g . d + d^T H d / 2)``."""
    problem, start, _, _ = problem_and_start("revolute", seed=5)
    lin = problem.linearize(start)
    diagonal = (np.diagonal(lin.H_yy, axis1=1, axis2=2).clip(1e-6), np.diag(lin.H_ss).clip(1e-6))
    delta_y, delta_s = problem.solve(lin, damping, diagonal)
    H_delta = (lin.H_yy @ delta_y[:, :, None])[:, :, 0] + 2.0 * (lin.H_ys @ delta_s)
    quad = float(np.sum(delta_y * H_delta)) + delta_s @ lin.H_ss @ delta_s
    explicit = -(np.sum(lin.g_y * delta_y) + lin.g_s @ delta_s + 0.5 * quad)
    ours = problem.linearized_cost_change(lin, delta_y, delta_s, damping, diagonal)
    assert ours == pytest.approx(explicit, rel=1e-9)


@pytest.mark.parametrize("kind", ["revolute", "prismatic"])
def test_screw_marginal_matches_gtsam_marginals(kind):
    """The Schur complement's inverse is gtsam.Marginals' joint marginal, at the start and with unit priors on the
    screw variables added (the estimator's fallback graph)."""
    problem, start, graph, values = problem_and_start(kind, seed=6)
    keys = gtsam.KeyVector(list(problem.model.keys))
    reference = gtsam.Marginals(graph, values).jointMarginalCovariance(keys).fullMatrix()
    assert rel(problem.screw_marginal(start), reference) < 1e-8
    with_priors = gtsam.NonlinearFactorGraph(problem.screw_graph)
    for key in problem.model.keys:
        dim = 2 if chr(gtsam.Symbol(key).chr()) in "wv" else 3
        noise = gtsam.noiseModel.Isotropic.Sigma(dim, 1.0)
        prior = (
            gtsam.PriorFactorUnit3(key, values.atUnit3(key), noise)
            if dim == 2
            else gtsam.PriorFactorPoint3(key, values.atPoint3(key), noise)
        )
        with_priors.add(prior)
    problem_priors = batch.BatchProblem(problem.model, with_priors, problem.screw_keys, problem.data)
    graph_priors = gtsam.NonlinearFactorGraph(graph)
    for i in range(problem.screw_graph.size(), with_priors.size()):
        graph_priors.add(with_priors.at(i))
    reference = gtsam.Marginals(graph_priors, values).jointMarginalCovariance(keys).fullMatrix()
    assert rel(problem_priors.screw_marginal(start), reference) < 1e-8


# ------------------------------------------------------------------------------------------------ whole solves
@pytest.mark.parametrize("kind", ["revolute", "prismatic"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_numpy_batch_gives_the_gtsam_estimate_at_k100(kind, seed):
    """K = 100 measurements added at once, one solve: the numpy batch (it must have run) and GTSAM's agree to 1e-6
    in twist, theta, marginal and band covariance, both hypotheses' costs and the joint type."""
    joint, measurements = trajectory(kind, seed)
    fast, reference = estimators(joint, measurements)
    a, b = fast.solve(), reference.solve()
    assert all(h._batch is not None for h in fast._hypotheses.values())
    assert all(h._batch is None for h in reference._hypotheses.values())
    assert a.joint_type == kind
    assert_same_estimate(a, b)


@pytest.mark.parametrize("kind", ["revolute", "prismatic"])
def test_online_updates_after_a_numpy_batch_agree(kind):
    """iSAM2 seeded from the numpy solution continues as from GTSAM's (measurements one by one after the batch,
    through the basin check at K = 64)."""
    joint, measurements = trajectory(kind, seed=3, K=70)
    fast, reference = estimators(joint, measurements[:40])
    for est in (fast, reference):
        est.solve()
    for T in measurements[40:]:
        for est in (fast, reference):
            est.add_kinematic(T)
        assert_same_estimate(fast.solve(), reference.solve(), tol=1e-6)


def test_vision_and_force_graphs_agree():
    """The numpy batch also takes the affordance, flow-scale prior and force factors (screw-only factors, linearised
    by GTSAM); the paper's force scenario gives the same estimates either way, with no kinematic block at all
    (forced: by default GTSAM solves graphs of fewer than 12 measurements) and with 20."""
    joint = JOINTS["sliding door"]
    rng = np.random.default_rng(0)
    pts = synthetic.panel_points(joint.T_world_base[:3, 3], np.array([1.0, 0, 0]), 0.3, 400, rng)
    direction = np.array([-1.0, 0.15, 0.0])
    flow = np.tile(0.05 * direction / np.linalg.norm(direction), (400, 1)) + rng.normal(0, 0.002, (400, 3))
    std = np.tile([0.05, 0.02, 0.005], (400, 1))
    measurements = joint.measurements(np.linspace(0, 0.05, 20), rng)
    fast, reference = estimators(joint, [], numpy_batch_min_measurements=0)
    for est in (fast, reference):
        est.add_affordance(pts, flow, std)
    assert_same_estimate(fast.solve(), reference.solve())
    assert fast._hypotheses["prismatic"]._batch is not None
    for est in (fast, reference):
        est.add_force(np.array([25.0, 0.0, 0.0]))
    assert_same_estimate(fast.solve(), reference.solve())
    assert fast._hypotheses["prismatic"]._batch is not None
    for T in measurements:
        for est in (fast, reference):
            est.add_kinematic(T)
    for est in (fast, reference):
        est._needs_batch = True  # a batch over vision, force and 20 kinematic blocks
    a, b = fast.solve(), reference.solve()
    assert fast._hypotheses["prismatic"]._batch is not None
    assert_same_estimate(a, b)


def test_graphs_with_other_factors_fall_back_to_gtsam():
    """A factor the numpy batch does not know (here a second prior on A(0)) sends the batch to GTSAM, and so do
    graphs of fewer than ``numpy_batch_min_measurements`` measurements."""
    joint, measurements = trajectory("revolute", seed=0, K=20)
    plain, extra = (ArticulationEstimator(joint.T_world_base) for _ in range(2))
    for est in (plain, extra):
        for T in measurements:
            est.add_kinematic(T)
    noise = gtsam.noiseModel.Isotropic.Sigma(6, 1e-2)
    for hyp in extra._hypotheses.values():
        hyp.add([gtsam.PriorFactorPose3(gtsam.symbol("a", 0), gtsam.Pose3(measurements[0]), noise)])
    plain.solve()
    extra.solve()
    assert all(h._batch is not None for h in plain._hypotheses.values())
    assert all(h._batch is None for h in extra._hypotheses.values())
    few = ArticulationEstimator(joint.T_world_base)
    for T in measurements[:11]:
        few.add_kinematic(T)
    few.solve()
    assert all(h._batch is None for h in few._hypotheses.values())
