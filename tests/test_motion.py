"""Arm kinematics against pybullet's, the QP IK, and screw tracking (part of the simulated-world issue)."""

import numpy as np
import pytest

from bench import synthetic
from pipeline import screw
from pipeline.control.motion import (
    ArmKinematics,
    DifferentialIK,
    IKConfig,
    UnreachableTargetError,
    default_iiwa_urdf,
    follow_reachable,
    grasp_frame,
    plan_regrasp,
    reach_along,
    track_screw,
)

TOOL = np.eye(4)
TOOL[2, 3] = 0.126  # [m] flange + a simple two-finger gripper
Q_READY = np.array([0, 0.6, 0, -1.4, 0, 1.1, 0.0])
HANDLE = np.array([0.85, 0.0, 0.5])  # [m] in the robot base frame


@pytest.fixture(scope="module")
def kin():
    return ArmKinematics(tool_offset=TOOL)


def test_forward_kinematics_matches_pybullet(rng):
    import pybullet as pb

    kin = ArmKinematics()  # link 7 frame, as pybullet reports it
    client = pb.connect(pb.DIRECT)
    try:
        robot = pb.loadURDF(str(default_iiwa_urdf()), useFixedBase=True, physicsClientId=client)
        for _ in range(10):
            q = rng.uniform(kin.lower, kin.upper)
            for i in range(7):
                pb.resetJointState(robot, i, q[i], physicsClientId=client)
            state = pb.getLinkState(robot, 6, computeForwardKinematics=True, physicsClientId=client)
            R = np.array(pb.getMatrixFromQuaternion(state[5])).reshape(3, 3)
            T = kin.T_world_ee(q)
            np.testing.assert_allclose(T[:3, 3], state[4], atol=1e-6)
            np.testing.assert_allclose(T[:3, :3], R, atol=1e-6)
    finally:
        pb.disconnect(client)


def test_jacobian_matches_finite_differences(rng, kin):
    for _ in range(5):
        q = rng.uniform(kin.lower, kin.upper)
        J = kin.jacobian(q)
        T0 = kin.T_world_ee(q)
        eps = 1e-6
        for i in range(7):
            dq = np.zeros(7)
            dq[i] = eps
            Tp, Tm = kin.T_world_ee(q + dq), kin.T_world_ee(q - dq)
            np.testing.assert_allclose((Tp[:3, 3] - Tm[:3, 3]) / (2 * eps), J[:3, i], atol=1e-6)
            dR = np.eye(4)
            dR[:3, :3] = Tp[:3, :3] @ Tm[:3, :3].T  # world-frame rotation increment
            np.testing.assert_allclose(screw.log(dR)[3:] / (2 * eps), J[3:, i], atol=1e-6)
        assert np.allclose(T0, kin.T_world_ee(q))


def test_ik_reaches_a_grasp_pose_within_limits(kin):
    ik = DifferentialIK(kin)
    target = synthetic.grasp_frame(HANDLE)
    q = ik.solve(Q_READY, target)
    T = kin.T_world_ee(q)
    assert np.linalg.norm(T[:3, 3] - HANDLE) < 1e-4
    assert np.all((q >= kin.lower) & (q <= kin.upper))


def test_unreachable_target_is_a_named_error_with_evidence(kin):
    ik = DifferentialIK(kin)
    far = synthetic.grasp_frame(np.array([2.5, 0.0, 0.5]))  # the arm reaches ~1.3 m
    with pytest.raises(UnreachableTargetError) as info:
        ik.solve(Q_READY, far, max_steps=3000)
    assert info.value.position_error > 1.0
    assert info.value.q.shape == (7,)


def test_bad_joint_vector_is_rejected(kin):
    with pytest.raises(ValueError, match="q must be"):
        kin.T_world_ee(np.zeros(6))
    with pytest.raises(ValueError, match="q must be"):
        kin.jacobian(np.full(7, np.nan))


@pytest.mark.parametrize(
    "name,span,speed",
    [
        ("right-hinged door", np.deg2rad(81), 0.5),
        ("bottom-hinged oven door", np.deg2rad(81), 0.5),
        ("sliding door", 0.3, 0.15),
    ],  # 90 % of a 90 deg door; a 0.3 m slide
)
def test_tracking_the_true_screw_opens_the_part(kin, name, span, speed):
    """Told the true twist, the QP IK follows T_WB exp(xi theta) over 90 % of the opening within limits
    (kinematics only: the SAPIEN oracle of the world issue is the real acceptance)."""
    joint = {j.name: j for j in synthetic.cabinet_joints()}[name]
    T_world_base = joint.T_world_base.copy()
    T_world_base[:3, 3] = HANDLE
    ik = DifferentialIK(kin)
    q_grasp = ik.solve(Q_READY, T_world_base)
    qs, thetas, errors = track_screw(ik, q_grasp, T_world_base, joint.twist_B, span, speed)
    assert thetas[-1] == pytest.approx(span)
    assert np.linalg.norm(errors[:, :3], axis=1).max() < 2e-3  # [m]
    assert np.degrees(np.linalg.norm(errors[:, 3:], axis=1).max()) < 1.0
    assert np.all((qs >= kin.lower) & (qs <= kin.upper))
    speeds = np.abs(np.diff(qs, axis=0)) / ik.config.dt
    assert np.all(speeds <= ik.velocity_limits + 1e-3)  # proxsuite's tolerance


def test_a_regrasp_turned_about_the_axis_lets_the_arm_follow_a_wide_door_further(kin):
    """A fridge-like door (handle 0.6 m from a vertical hinge, swinging toward the robot through 110 deg): one
    rigid grasp follows only part of it; the planned re-grasp keeps the grasp point, turns the hand about the
    vertical, and reaches further."""
    ik = DifferentialIK(kin, IKConfig(dt=1 / 30))
    T_grasp = grasp_frame(np.array([0.7, 0.2, 0.2]))  # approach +x, into the door
    hinge = T_grasp[:3, 3] + [0.0, 0.6, 0.0]
    omega = np.array([0.0, 0.0, -1.0])  # the handle swings toward -x, toward the robot
    twist_world = np.r_[-np.cross(omega, hinge), omega]
    span = np.radians(110)
    q_grasp = ik.solve(Q_READY, T_grasp)
    thetas, qs = follow_reachable(ik, q_grasp, T_grasp, twist_world, span, 0.3)
    assert 0.2 < thetas[-1] < span - 0.2  # the arm follows some of the way, not all of it
    k = int(0.9 * (len(thetas) - 1))
    T_back = screw.exp(twist_world, thetas[k]) @ T_grasp
    rotations = tuple(np.radians([-60.0, -30.0, 0.0, 30.0, 60.0]))
    plan = plan_regrasp(ik, qs[k], T_back, twist_world, span - thetas[k], 0.0, rotations, 0.3, 0.1)
    assert plan is not None
    assert plan.rotation in rotations and plan.rotation != 0.0
    np.testing.assert_allclose(plan.T_world_grasp[:3, 3], T_back[:3, 3], atol=1e-9)  # same grasp point
    R_turn = plan.T_world_grasp[:3, :3] @ T_back[:3, :3].T
    np.testing.assert_allclose(R_turn @ [0, 0, 1.0], [0, 0, 1.0], atol=1e-9)  # turned about the vertical only
    assert np.degrees(np.arccos((np.trace(R_turn) - 1) / 2)) == pytest.approx(abs(np.degrees(plan.rotation)))
    np.testing.assert_allclose(kin.T_world_ee(plan.q_grasp)[:3, 3], T_back[:3, 3], atol=2e-3)
    assert thetas[k] + plan.reach > thetas[-1] + np.radians(10)
    assert plan.reach == pytest.approx(
        reach_along(ik, plan.q_grasp, plan.T_world_grasp, twist_world, span - thetas[k], 0.3)
    )


def test_plan_regrasp_refuses_a_prismatic_motion(kin):
    ik = DifferentialIK(kin, IKConfig(dt=1 / 30))
    T_grasp = grasp_frame(np.array([0.75, 0.0, 0.35]))
    with pytest.raises(ValueError, match="revolute"):
        plan_regrasp(ik, Q_READY, T_grasp, np.r_[-1.0, 0, 0, 0, 0, 0], 0.3, 0.0, (0.5,), 0.1, 0.1)
