"""Screw identities against independent implementations (scipy's matrix exponential and rotations)."""

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from pipeline import screw


def random_twists(rng: np.random.Generator, n: int) -> np.ndarray:
    xi = rng.normal(size=(n, 6))
    xi[:, 3:] *= rng.uniform(0, 3.0, (n, 1)) / np.linalg.norm(xi[:, 3:], axis=1, keepdims=True)  # |omega| < 3
    return xi


def test_hat_vee_roundtrip_and_cross_product(rng):
    xi = rng.normal(size=6)
    assert np.allclose(screw.vee(screw.hat(xi)), xi)
    w, p = rng.normal(size=3), rng.normal(size=3)
    assert np.allclose(screw.hat3(w) @ p, np.cross(w, p))


def test_exp_matches_the_matrix_exponential(rng):
    for xi in random_twists(rng, 50):
        theta = rng.uniform(-2, 2)
        np.testing.assert_allclose(screw.exp(xi, theta), expm(screw.hat(xi) * theta), atol=1e-10)


def test_exp_matches_the_papers_closed_form_for_unit_omega(rng):
    w = rng.normal(size=3)
    w /= np.linalg.norm(w)
    v, theta = rng.normal(size=3), 0.8
    R = Rotation.from_rotvec(w * theta).as_matrix()  # independent rotation implementation
    t = (np.eye(3) - R) @ np.cross(w, v) + np.outer(w, w) @ v * theta
    T = screw.exp(np.concatenate([v, w]), theta)
    np.testing.assert_allclose(T[:3, :3], R, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], t, atol=1e-12)


def test_log_inverts_exp_including_tiny_and_near_pi_rotations(rng):
    xis = random_twists(rng, 50)
    xis[0, 3:] = 0.0  # pure translation
    xis[1, 3:] = [1e-9, 0, 0]
    xis[2, 3:] = [0, 0, np.pi - 1e-7]
    xis[3, 3:] = [0, np.pi - 1e-3, 0]
    for xi in xis:
        np.testing.assert_allclose(screw.log(screw.exp(xi)), xi, atol=1e-6)
    T = screw.exp_batch(xis)
    np.testing.assert_allclose(screw.exp_batch(screw.log_batch(T)), T, rtol=0, atol=1e-8)


def test_gtsam_order_conversion_is_the_only_reordering():
    xi = np.arange(6.0)
    assert screw.to_gtsam_order(xi).tolist() == [3, 4, 5, 0, 1, 2]
    assert np.allclose(screw.from_gtsam_order(screw.to_gtsam_order(xi)), xi)
    import gtsam

    T = gtsam.Pose3.Expmap(screw.to_gtsam_order(xi * 0.1)).matrix()
    np.testing.assert_allclose(T, screw.exp(xi * 0.1), atol=1e-12)


@pytest.mark.parametrize(
    "joint_type,axis,point,pitch",
    [
        ("revolute", [0, 0, 1.0], [0.3, -0.2, 0.0], 0.0),
        ("revolute", [1.0, 1, 0], [0, 0, 0.5], 0.02),
        ("prismatic", [0.2, 1.0, 0], None, 0.0),
    ],
)
def test_joint_parameters_roundtrip(joint_type, axis, point, pitch):
    xi = screw.twist_from_joint(joint_type, axis, point, pitch)
    joint = screw.joint_from_twist(2.5 * xi)  # any scale
    assert joint.joint_type == joint_type
    np.testing.assert_allclose(joint.axis_direction, np.asarray(axis) / np.linalg.norm(axis), atol=1e-12)
    assert joint.pitch == pytest.approx(pitch)
    if point is not None:
        np.testing.assert_allclose(joint.axis_point, point, atol=1e-12)  # the given points are closest to 0


def test_revolute_twist_moves_points_on_circles_about_the_axis():
    xi = screw.twist_from_joint("revolute", [0, 0, 1.0], [0.5, 0, 0])
    p = np.array([0.5, -0.3, 0.2, 1.0])
    for theta in np.linspace(0, np.pi, 7):
        q = screw.exp(xi, theta) @ p
        assert np.linalg.norm(q[:2] - [0.5, 0]) == pytest.approx(0.3) and q[2] == pytest.approx(0.2)


def test_prismatic_check_is_scale_free_and_uses_the_axis_distance():
    near = screw.twist_from_joint("revolute", [0, 0, 1.0], [50.0, 0, 0])  # axis 50 m from the grasp
    far = screw.twist_from_joint("revolute", [0, 0, 1.0], [200.0, 0, 0])  # 200 m: a drawer in practice
    for s in (1e-3, 1.0, 1e3):
        assert not screw.is_prismatic(near * s)
        assert screw.is_prismatic(far * s)
    xi_n, scale = screw.normalize_twist(far * 7)
    assert np.allclose(xi_n[3:], 0) and np.linalg.norm(xi_n[:3]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="zero"):
        screw.is_prismatic(np.zeros(6))


def test_tangent_similarity():
    door = screw.twist_from_joint("revolute", [0, 0, 1.0], [0, 0.5, 0])
    pts = np.zeros((1, 3))
    assert screw.tangent_similarity(door, door, pts) == pytest.approx(1.0)
    assert screw.tangent_similarity(door, -door, pts) == pytest.approx(-1.0)
    slide = screw.twist_from_joint("prismatic", [0, 1.0, 0])  # perpendicular to the door's motion at 0
    assert screw.tangent_similarity(door, slide, pts) == pytest.approx(0.0, abs=1e-12)
    assert screw.tangent_similarity(door, 3 * door, pts) == pytest.approx(1.0)  # scale-free


def test_check_rigid_transform_rejects_bad_matrices():
    with pytest.raises(ValueError, match="T_x"):
        screw.check_rigid_transform(np.eye(3), "T_x")
    bad = np.eye(4)
    bad[0, 0] = 2
    with pytest.raises(ValueError, match="orthonormal"):
        screw.check_rigid_transform(bad, "T_x")
    bad = np.eye(4)
    bad[1, 3] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        screw.check_rigid_transform(bad, "T_x")
