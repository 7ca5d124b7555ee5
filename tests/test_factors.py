"""Every factor's analytic Jacobian against central finite differences, and the force residual's meaning."""

import gtsam
import numpy as np
import pytest

from pipeline import screw
from pipeline.estimation import factors


def numeric_jacobian(f, x0: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """d f / d x for a vector argument, central differences."""
    cols = []
    for i in range(len(x0)):
        dx = np.zeros_like(x0)
        dx[i] = eps
        cols.append((f(x0 + dx) - f(x0 - dx)) / (2 * eps))
    return np.stack(cols, axis=1)


def numeric_pose_jacobian(f, T: gtsam.Pose3, eps: float = 1e-6) -> np.ndarray:
    """d f / d delta for a right perturbation T exp(delta), delta = [omega; v] (GTSAM's retraction)."""
    return numeric_jacobian(lambda d: f(T.compose(gtsam.Pose3.Expmap(d))), np.zeros(6), eps)


def random_pose(rng: np.random.Generator) -> gtsam.Pose3:
    return gtsam.Pose3.Expmap(rng.normal(size=6))


def test_affordance_jacobian_matches_finite_differences(rng):
    T_world_B = random_pose(rng).matrix()
    pts = rng.normal(size=(7, 3))
    data = factors.AffordanceData.from_world(T_world_B, pts, rng.normal(size=(7, 3)), rng.uniform(0.01, 0.1, (7, 3)))
    xi, scale = rng.normal(size=6), 0.7
    _, J, J_scale = data.residual(xi, scale, want_jacobian=True)
    J = J.copy()
    np.testing.assert_allclose(J, numeric_jacobian(lambda x: data.residual(x, scale)[0], xi), rtol=1e-5, atol=1e-5)
    J_num = numeric_jacobian(lambda s: data.residual(xi, s[0])[0], np.array([scale]))
    np.testing.assert_allclose(J_scale, J_num, rtol=1e-5, atol=1e-5)


def test_affordance_residual_is_zero_for_the_label_flow(rng):
    """Flow labels made by the docs/architecture.md convention are fitted exactly by the true twist."""
    T_world_B = random_pose(rng).matrix()
    xi = screw.twist_from_joint("revolute", [0, 0, 1.0], [0.3, -0.2, 0.0])
    pts_B = rng.normal(size=(20, 3))
    pts_B_moved = (screw.exp(xi, 0.05)[:3, :3] @ pts_B.T).T + screw.exp(xi, 0.05)[:3, 3]
    R, t = T_world_B[:3, :3], T_world_B[:3, 3]
    data = factors.AffordanceData.from_world(
        T_world_B, pts_B @ R.T + t, (pts_B_moved - pts_B) @ R.T, np.full((20, 3), 0.01)
    )
    r, _, _ = data.residual(screw.to_gtsam_order(xi))
    assert np.abs(r).max() < 1e-10


@pytest.mark.parametrize("one_sided", [False, True])
def test_force_jacobian_matches_finite_differences(rng, one_sided):
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    contact = rng.normal(size=3)
    for _ in range(5):
        xi = rng.normal(size=6)
        s, J = factors.force_residual(xi, direction, contact, one_sided)
        J_num = numeric_jacobian(lambda x: np.array([factors.force_residual(x, direction, contact, one_sided)[0]]), xi)
        np.testing.assert_allclose(J, J_num, rtol=1e-5, atol=1e-6)


def test_force_residual_measures_motion_out_of_the_force_plane():
    up = np.array([0.0, 0.0, 1.0])
    slide = screw.to_gtsam_order(np.array([0.0, 1.0, 0.0, 0, 0, 0]))  # moves in the plane z = 0
    lift = screw.to_gtsam_order(np.array([0.0, 0.0, -1.0, 0, 0, 0]))  # moves against the reaction force
    assert factors.force_residual(slide, up, np.zeros(3))[0] == pytest.approx(0.0)
    assert factors.force_residual(lift, up, np.zeros(3))[0] == pytest.approx(-1.0)
    # scale-free: the same motion at twice the speed has the same residual
    assert factors.force_residual(3 * lift, up, np.zeros(3))[0] == pytest.approx(-1.0)
    # one-sided: moving along +F (away from the block) is allowed, -F is not
    assert factors.force_residual(-lift, up, np.zeros(3), one_sided=True)[0] == 0.0
    assert factors.force_residual(lift, up, np.zeros(3), one_sided=True)[0] == pytest.approx(-1.0)


def test_force_residual_uses_the_contact_velocity_of_a_hinge():
    """A door hinged on z through (0, 0.5, 0): the contact at the origin moves along -x... or +x by sign."""
    xi = screw.to_gtsam_order(screw.twist_from_joint("revolute", [0, 0, 1.0], [0, 0.5, 0]))
    u = screw.velocity_at(screw.from_gtsam_order(xi), np.zeros((1, 3)))[0]
    assert abs(factors.force_residual(xi, u / np.linalg.norm(u), np.zeros(3))[0]) == pytest.approx(1.0)
    assert factors.force_residual(xi, np.array([0, 1.0, 0]), np.zeros(3))[0] == pytest.approx(0.0, abs=1e-12)


def test_articulation_jacobians_match_finite_differences(rng):
    xi, theta = rng.normal(size=6), 0.7
    T_A, T_B = random_pose(rng), random_pose(rng)
    _, H = factors.articulation_residual(xi, theta, T_A, T_B)
    np.testing.assert_allclose(
        H[0], numeric_jacobian(lambda x: factors.articulation_residual(x, theta, T_A, T_B)[0], xi), atol=1e-5
    )
    H_theta = numeric_jacobian(lambda t: factors.articulation_residual(xi, t[0], T_A, T_B)[0], np.array([theta]))
    np.testing.assert_allclose(H[1], H_theta, atol=1e-5)
    np.testing.assert_allclose(
        H[2], numeric_pose_jacobian(lambda T: factors.articulation_residual(xi, theta, T, T_B)[0], T_A), atol=1e-5
    )
    np.testing.assert_allclose(
        H[3], numeric_pose_jacobian(lambda T: factors.articulation_residual(xi, theta, T_A, T)[0], T_B), atol=1e-5
    )


def test_articulation_residual_vanishes_on_the_model(rng):
    xi = screw.twist_from_joint("revolute", [1.0, 0, 0], [0, 0.4, 0.1])
    T_B = random_pose(rng)
    T_A = T_B.compose(gtsam.Pose3(screw.exp(xi, 0.9)))
    r, _ = factors.articulation_residual(screw.to_gtsam_order(xi), 0.9, T_A, T_B)
    assert np.abs(r).max() < 1e-10


@pytest.mark.parametrize("model", [factors.RevoluteModel(), factors.PrismaticModel()], ids=lambda m: m.joint_type)
def test_screw_model_jacobians_match_finite_differences(rng, model):
    values = gtsam.Values()
    assert model.insert(values, rng.normal(size=6))
    xi, J = model.twist(values)
    for key, J_key in zip(model.keys, J, strict=True):
        dim = J_key.shape[1]

        def twist_at(delta, key=key, dim=dim):
            moved = gtsam.Values(values)
            shift = gtsam.VectorValues()
            for k in model.keys:
                shift.insert(k, delta if k == key else np.zeros(2 if k != gtsam.symbol("p", 0) else 3))
            return model.twist(moved.retract(shift))[0]

        np.testing.assert_allclose(J_key, numeric_jacobian(twist_at, np.zeros(dim)), atol=1e-6)


@pytest.mark.parametrize("model", [factors.RevoluteModel(), factors.PrismaticModel()], ids=lambda m: m.joint_type)
def test_screw_models_satisfy_their_constraints(rng, model):
    values = gtsam.Values()
    model.insert(values, rng.normal(size=6))
    xi, _ = model.twist(values)
    w, v = xi[:3], xi[3:]
    if model.joint_type == "revolute":
        assert np.linalg.norm(w) == pytest.approx(1.0) and w @ v == pytest.approx(0.0, abs=1e-12)
    else:
        assert not w.any() and np.linalg.norm(v) == pytest.approx(1.0)


def test_screw_factor_chains_the_model_jacobian(rng):
    """A CustomFactor's linearisation equals (d r / d xi)(d xi / d variables), whitened."""
    model = factors.RevoluteModel()
    values = gtsam.Values()
    model.insert(values, rng.normal(size=6))
    T_A, T_B = random_pose(rng), random_pose(rng)
    Q, A, B = gtsam.symbol("q", 0), gtsam.symbol("a", 0), gtsam.symbol("b", 0)
    values.insert(Q, np.array([0.3]))
    values.insert(A, T_A)
    values.insert(B, T_B)
    sigmas = np.array([1e-3] * 3 + [2e-3] * 3)
    fac = factors.articulation_factor(model, Q, A, B, 1e-3, 2e-3)
    xi, J_model = model.twist(values)
    r, H = factors.articulation_residual(xi, 0.3, T_A, T_B)
    assert fac.error(values) == pytest.approx(0.5 * np.sum((r / sigmas) ** 2))
    Ab = fac.linearize(values).jacobian()[0]
    expected = np.hstack([H[0] @ J_model[0], H[0] @ J_model[1], H[1], H[2], H[3]]) / sigmas[:, None]
    np.testing.assert_allclose(Ab, expected, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("model", [factors.RevoluteModel(), factors.PrismaticModel()], ids=lambda m: m.joint_type)
def test_screw_model_project_matches_its_variables(rng, model):
    """project() in numpy and the variables insert() creates describe the same twist."""
    for _ in range(5):
        xi = rng.normal(size=6)
        values = gtsam.Values()
        assert model.insert(values, xi)
        np.testing.assert_allclose(model.twist(values)[0], model.project(xi), atol=1e-12)


@pytest.mark.parametrize("model", [factors.RevoluteModel(), factors.PrismaticModel()], ids=lambda m: m.joint_type)
def test_compressed_affordance_factor_has_the_full_factors_error_and_normal_equations(rng, model):
    """The (m + 1)-row factor handed to GTSAM carries exactly |r|^2, J^T J and J^T r of the 3N-row residual."""
    T_world_B = random_pose(rng).matrix()
    n = 50
    data = factors.AffordanceData.from_world(
        T_world_B, rng.normal(size=(n, 3)), 0.05 * rng.normal(size=(n, 3)), rng.uniform(0.01, 0.1, (n, 3))
    )
    key_scale = gtsam.symbol("c", 0)
    values = gtsam.Values()
    model.insert(values, rng.normal(size=6))
    values.insert(key_scale, np.array([0.2]))
    fac = factors.affordance_factor(model, key_scale, data)
    xi, J_model = model.twist(values)
    scale = np.exp(0.2)
    r, J_xi, J_scale = data.residual(xi, scale, want_jacobian=True)
    J = np.hstack([J_xi @ Jm for Jm in J_model] + [J_scale * scale])  # columns: variables, log scale
    assert fac.error(values) == pytest.approx(0.5 * r @ r, rel=1e-10)
    Ab = fac.linearize(values).jacobian()  # (A, b) with the linear model |A delta - b|^2
    A, b = Ab[0], Ab[1]
    np.testing.assert_allclose(A.T @ A, J.T @ J, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(A.T @ b, -J.T @ r, rtol=1e-8, atol=1e-8)
    assert b @ b == pytest.approx(r @ r, rel=1e-8)
