"""Procedural articulated objects: the ground truth they carry agrees with the SAPIEN articulation built."""

import glob
import os

import numpy as np
import pytest

from pipeline import screw
from sim import objects

LAVAPIPE = sorted(glob.glob("/usr/share/vulkan/icd.d/lvp_icd*.json"))  # Mesa's CPU Vulkan (scripts/setup.sh)


@pytest.fixture(scope="module")
def scene():
    if "VK_ICD_FILENAMES" not in os.environ and LAVAPIPE:
        os.environ["VK_ICD_FILENAMES"] = LAVAPIPE[0]
    sapien = pytest.importorskip("sapien")
    try:
        return sapien.Scene()
    except RuntimeError as err:
        pytest.skip(f"no Vulkan device for SAPIEN: {err}")


def _matrix(pose) -> np.ndarray:
    return np.asarray(pose.to_transformation_matrix(), dtype=np.float64)


def test_cabinet_parts_look_alike_but_move_differently():
    spec = objects.ambiguous_cabinet()
    assert [p.joint_type for p in spec.parts] == ["revolute", "revolute", "prismatic", "prismatic"]
    assert len({tuple(p.panel[1]) for p in spec.parts}) == 1  # identical doors
    assert len({tuple(p.handle[1]) for p in spec.parts}) == 1  # identical handles
    for part in spec.parts:  # opening moves every handle out of the front or along it, never into the cabinet
        v = screw.point_velocity(part.twist_O(), part.handle_center_O[None])[0]
        assert v[0] >= -1e-9


def test_ground_truth_matches_the_built_articulation(scene):
    spec = objects.ambiguous_cabinet()
    T_world_O = np.eye(4)
    T_world_O[:3, :3] = np.array([[-1.0, 0, 0], [0, -1, 0], [0, 0, 1]])  # front faces a robot at the origin
    T_world_O[:3, 3] = [1.3, 0.0, 0.0]
    articulation, links = objects.build(scene, spec, T_world_O)
    assert articulation.get_dof() == 4
    limits = np.asarray(articulation.get_qlimits())
    for i, part in enumerate(spec.parts):
        np.testing.assert_allclose(limits[i], part.limits, atol=1e-6)
        xi_world = part.twist_in(T_world_O)
        articulation.set_qpos(np.zeros(4))
        T0 = _matrix(links[i].get_entity_pose())
        theta = 0.6 * part.limits[1]
        q = np.zeros(4)
        q[i] = theta
        articulation.set_qpos(q)
        T1 = _matrix(links[i].get_entity_pose())
        np.testing.assert_allclose(T1 @ screw.inverse_transform(T0), screw.exp(xi_world, theta), atol=1e-5)
        for j, other in enumerate(links):  # the other doors stay put
            if j != i:
                articulation.set_qpos(np.zeros(4))
                T_closed = _matrix(other.get_entity_pose())
                articulation.set_qpos(q)
                np.testing.assert_allclose(_matrix(other.get_entity_pose()), T_closed, atol=1e-6)


def test_pushing_along_the_true_motion_opens_each_part_and_pulling_a_slider_does_not(scene):
    spec = objects.ambiguous_cabinet()
    T_world_O = np.eye(4)
    T_world_O[:3, 3] = [0.0, 3.0, 0.0]  # out of the way of the other test's cabinet
    articulation, links = objects.build(scene, spec, T_world_O)
    scene.set_timestep(1 / 240)
    for i, part in enumerate(spec.parts):
        articulation.set_qpos(np.zeros(4))
        articulation.set_qvel(np.zeros(4))
        handle = T_world_O[:3, :3] @ part.handle_center_O + T_world_O[:3, 3]
        direction = T_world_O[:3, :3] @ screw.point_velocity(part.twist_O(), part.handle_center_O[None])[0]
        direction /= np.linalg.norm(direction)
        T_closed = _matrix(links[i].get_entity_pose())
        for _ in range(120):  # 0.5 s of a 20 N push at the handle, along the handle's initial motion
            moved = _matrix(links[i].get_entity_pose()) @ screw.inverse_transform(T_closed)
            links[i].add_force_at_point(20.0 * direction, moved[:3, :3] @ handle + moved[:3, 3])
            scene.step()
        q = np.asarray(articulation.get_qpos())
        assert q[i] > 0.05 * part.limits[1], (part.name, q)
        assert np.all(np.isfinite(q))
    slider = 3
    articulation.set_qpos(np.zeros(4))
    articulation.set_qvel(np.zeros(4))
    handle = spec.parts[slider].handle_center_O + T_world_O[:3, 3]
    for _ in range(120):  # pull the sliding door straight out of the front: it must not move
        links[slider].add_force_at_point(np.array([20.0, 0, 0]), handle)
        scene.step()
    assert abs(np.asarray(articulation.get_qpos())[slider]) < 1e-3


FAMILY_SEEDS = [(name, seed) for name in sorted(objects.FAMILIES) for seed in (0, 1, 2)]


@pytest.mark.parametrize("name,seed", FAMILY_SEEDS)
def test_every_family_builds_with_consistent_ground_truth(scene, name, seed):
    spec = objects.random_object(seed, name)
    assert spec == objects.random_object(seed, name)  # the same seed, the same object
    T_world_O = np.eye(4)
    T_world_O[:3, 3] = [5.0 + 3 * seed, 3.0 * sorted(objects.FAMILIES).index(name), 0.0]  # apart from the others
    articulation, links = objects.build(scene, spec, T_world_O)
    for i, part in enumerate(spec.parts):
        v = screw.point_velocity(part.twist_O(), part.handle_center_O[None])[0]
        assert v[0] > -1e-9 and np.linalg.norm(v) > 0  # the handle moves out of the front or along it
        q = np.zeros(len(spec.parts))
        articulation.set_qpos(q)
        T0 = _matrix(links[i].get_entity_pose())
        q[i] = 0.5 * part.limits[1]
        articulation.set_qpos(q)
        T1 = _matrix(links[i].get_entity_pose())
        np.testing.assert_allclose(
            T1 @ screw.inverse_transform(T0), screw.exp(part.twist_in(T_world_O), q[i]), atol=1e-5
        )


def test_families_vary_with_the_seed():
    drawn = [objects.random_object(seed) for seed in range(40)]
    assert len({spec.name for spec in drawn}) >= 6
    widths = {round(spec.parts[0].panel[1][1], 4) for spec in drawn}
    assert len(widths) > 20
    with pytest.raises(ValueError, match="unknown object family"):
        objects.random_object(0, "spaceship")
