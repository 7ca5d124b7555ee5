"""The simulated world: the oracle opens every door of the ambiguous cabinet, compliance, sensors, determinism."""

import numpy as np
import pytest

from pipeline import screw
from pipeline.control.motion import DifferentialIK, grasp_frame
from pipeline.robot_interface import backproject
from sim.articulated import distance_to_triangles  # noqa: E402
from sim.oracle import open_with_true_twist  # noqa: E402
from sim.world import World  # noqa: E402


@pytest.fixture(scope="module")
def world():
    return World()


@pytest.mark.slow
@pytest.mark.parametrize("index", [0, 1, 2, 3])
def test_oracle_opens_and_closes_each_cabinet_door(world, index):
    """Told the true twist, the arm opens each door past 90 % of its range and closes it again, within joint
    limits, with the grasp point never more than 5 mm from the handle."""
    result = open_with_true_twist(world, index)
    part = world.model.parts[index]
    assert result.grasped
    assert result.opened_fraction >= 0.9, result
    assert abs(result.closed_to) <= 0.05 * part.limits[1], result
    assert result.max_grasp_separation <= 5e-3, result
    assert result.within_joint_limits


def test_forward_kinematics_of_the_encoders_is_the_simulated_tool_pose(world):
    T_model = world.read_T_world_ee()
    T_true = world.T_world_ee_true()
    assert np.linalg.norm(T_model[:3, 3] - T_true[:3, 3]) < 1e-4
    assert np.abs(T_model[:3, :3] - T_true[:3, :3]).max() < 1e-4


def test_pulling_a_closed_sliding_door_straight_back_is_blocked():
    """Commanded the wrong way, the door does not move, the wrist force rises, nothing blows up."""
    world = World()
    slider = 3
    ik = DifferentialIK(world.kinematics)
    T_grasp = grasp_frame(world.handle_world(slider))
    q = ik.solve(world.read_joints(), T_grasp)
    for a in np.linspace(0, 1, 240):
        world.command_joints((1 - a) * world.read_joints() + a * q)
        world.step()
    for _ in range(120):
        world.step()
    assert world.close_gripper()
    pulled = T_grasp.copy()
    pulled[:3, 3] -= 0.05 * T_grasp[:3, 2]  # 5 cm straight back toward the robot
    q_pull = ik.solve(q, pulled)
    threshold = 25.0  # [N] where a controller would stop pulling and record a force factor
    force = np.zeros(3)
    for a in np.linspace(0, 1, 240):
        world.command_joints((1 - a) * q + a * q_pull)
        world.step()
        force = world.read_wrench()[:3]
        assert np.all(np.isfinite(force)) and np.all(np.isfinite(world.read_joints()))
        if np.linalg.norm(force) > threshold:
            break
    world.open_gripper()
    assert np.linalg.norm(force) > threshold
    assert np.abs(world.part_joint_positions()).max() < 1e-3  # [m]: the door (and every other part) stayed shut
    assert force @ T_grasp[:3, 2] > 0.7 * np.linalg.norm(force)  # the door holds the hand back


def test_camera_sees_the_parts_where_they_are(world):
    frame = world.read_camera()
    assert frame.rgb.shape == (480, 640, 3) and frame.depth.shape == (480, 640)
    assert np.isin(frame.segmentation, world.built.base_segmentation_ids).sum() > 500  # the carcass is seen too
    for index, seg_ids in enumerate(world.built.part_segmentation_ids):
        mask = np.isin(frame.segmentation, seg_ids)
        assert mask.sum() > 500, f"part {index} hardly visible"
        points = backproject(frame, mask)
        # every back-projected point lies on the part's surface (its triangles, where the part is now)
        T_link_world = screw.inverse_transform(
            np.asarray(world.part_links[index].get_entity_pose().to_transformation_matrix(), dtype=np.float64)
        )
        tris = world.model.parts[index].triangles_link
        worst = max(distance_to_triangles((T_link_world @ np.r_[p, 1.0])[:3], tris) for p in points[::25])
        assert worst < 0.005, f"part {index}: a seen point {worst * 1e3:.1f} mm off its surface"


def test_same_seed_same_trajectory():
    a = open_with_true_twist(World(), 2).q_trajectory
    b = open_with_true_twist(World(), 2).q_trajectory
    np.testing.assert_array_equal(a, b)


def test_sensor_noise_is_seeded():
    from sim.world import WorldConfig

    readings = []
    for _ in range(2):
        noisy = World(config=WorldConfig(encoder_noise=1e-3, wrench_noise=0.5, seed=7))
        readings.append(np.concatenate([noisy.read_joints(), noisy.read_wrench()]))
    np.testing.assert_array_equal(readings[0], readings[1])
    clean = World()
    assert 1e-4 < np.abs(readings[0][:7] - clean.read_joints()).max() < 5e-3
