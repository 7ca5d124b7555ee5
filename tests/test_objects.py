"""Procedural articulated objects: written as URDF, loaded through the one loader (sim.articulated), and the ground
truth the loader reads agrees with what the generator meant and with the SAPIEN articulation built from the file."""

import glob
import os

import numpy as np
import pytest

from pipeline import screw
from sim import objects

LAVAPIPE = sorted(glob.glob("/usr/share/vulkan/icd.d/lvp_icd*.json"))  # Mesa's CPU Vulkan (scripts/setup.sh)


@pytest.fixture(scope="module")
def sapien_ok():
    if "VK_ICD_FILENAMES" not in os.environ and LAVAPIPE:
        os.environ["VK_ICD_FILENAMES"] = LAVAPIPE[0]
    import sapien

    try:
        sapien.Scene()
    except RuntimeError as err:
        pytest.fail(f"no Vulkan device for SAPIEN ({err}): bash scripts/setup.sh installs Mesa's lavapipe")


def _matrix(pose) -> np.ndarray:
    return np.asarray(pose.to_transformation_matrix(), dtype=np.float64)


def _world(model, T_world_O):
    from sim.world import World, WorldConfig

    return World(model, WorldConfig(T_world_object=T_world_O))


def test_cabinet_parts_look_alike_but_move_differently():
    spec = objects.ambiguous_cabinet()
    assert [p.joint_type for p in spec.parts] == ["revolute", "revolute", "prismatic", "prismatic"]
    assert len({tuple(p.panel[1]) for p in spec.parts}) == 1  # identical doors
    assert len({tuple(p.handle[1]) for p in spec.parts}) == 1  # identical handles
    model = objects.model(spec)
    for part in model.parts:  # opening moves every handle out of the front or along it, never into the cabinet
        assert part.named_handle
        v = screw.velocity_at(part.twist_O(), part.grasp_O[None])[0]
        assert v[0] >= -1e-9
        np.testing.assert_allclose(part.normal_O, [1.0, 0, 0], atol=1e-9)  # the front faces +x of O


def test_look_alike_cabinets_hide_how_their_doors_move():
    """The training family for hedging: every door of a look-alike cabinet has the same panel and handle, the
    motions behind them vary from cabinet to cabinet, and each motion opens outward or along the front."""
    motions = set()
    for seed in range(12):
        spec = objects.lookalike_cabinet(seed)
        assert spec.name == objects.LOOKALIKE
        assert len({tuple(p.panel[1]) for p in spec.parts}) == 1 and len({tuple(p.handle[1]) for p in spec.parts}) == 1
        for door, part in enumerate(spec.parts):  # the handle sits centred on its door
            np.testing.assert_allclose(part.handle[0][1:], part.panel[0][1:], atol=1e-12)
            motions.add((door, part.name.split(", ")[1]))
        for part in objects.model(spec).parts:
            v = screw.velocity_at(part.twist_O(), part.grasp_O[None])[0]
            assert v[0] >= -1e-9 and np.linalg.norm(v) > 1e-3
    assert len(motions) >= 12  # most (door, motion) pairs occur: where a door is says little of how it moves
    assert objects.lookalike_cabinet(3) == objects.lookalike_cabinet(3)
    with pytest.raises(ValueError, match="four of 'left', 'right', 'drawer', 'slide'"):
        objects.ambiguous_cabinet(motions=("left", "left", "up", "drawer"))


def test_the_loaded_ground_truth_is_what_the_generator_meant():
    spec = objects.ambiguous_cabinet()
    model = objects.model(spec)
    assert [p.name for p in model.parts] == [p.name for p in spec.parts]
    for meant, loaded in zip(spec.parts, model.parts, strict=True):
        assert loaded.joint_type == meant.joint_type
        assert loaded.limits == pytest.approx(meant.limits)
        np.testing.assert_allclose(loaded.axis_O, meant.axis_O, atol=1e-12)
        if meant.joint_type == "revolute":
            np.testing.assert_allclose(loaded.point_O, meant.point_O, atol=1e-12)
        (cx, cy, cz), (hx, _, _) = meant.handle
        np.testing.assert_allclose(loaded.grasp_O, [cx + hx, cy, cz], atol=2e-3)  # the middle of the handle's front


def test_ground_truth_matches_the_built_articulation(sapien_ok):
    T_world_O = np.eye(4)
    T_world_O[:3, :3] = np.array([[-1.0, 0, 0], [0, -1, 0], [0, 0, 1]])  # front faces a robot at the origin
    T_world_O[:3, 3] = [1.3, 0.0, 0.0]
    world = _world(objects.ambiguous_cabinet(), T_world_O)
    links = world.part_links
    assert world.object.get_dof() == 4
    for i, part in enumerate(world.model.parts):
        xi_world = part.twist_in(T_world_O)
        world.set_part_positions(np.zeros(4))
        T0 = _matrix(links[i].get_entity_pose())
        theta = 0.6 * part.limits[1]
        q = np.zeros(4)
        q[i] = theta
        world.set_part_positions(q)
        np.testing.assert_allclose(world.part_joint_positions(), q, atol=1e-6)
        T1 = _matrix(links[i].get_entity_pose())
        np.testing.assert_allclose(T1 @ screw.inverse_transform(T0), screw.exp(xi_world, theta), atol=1e-5)
        for j, other in enumerate(links):  # the other doors stay put
            if j != i:
                world.set_part_positions(np.zeros(4))
                T_closed = _matrix(other.get_entity_pose())
                world.set_part_positions(q)
                np.testing.assert_allclose(_matrix(other.get_entity_pose()), T_closed, atol=1e-6)


def test_pushing_along_the_true_motion_opens_each_part_and_pulling_a_slider_does_not(sapien_ok):
    T_world_O = np.eye(4)
    T_world_O[:3, 3] = [0.0, 3.0, 0.0]
    world = _world(objects.ambiguous_cabinet(), T_world_O)
    links = world.part_links
    for i, part in enumerate(world.model.parts):
        world.set_part_positions(np.zeros(4))
        handle = T_world_O[:3, :3] @ part.grasp_O + T_world_O[:3, 3]
        direction = T_world_O[:3, :3] @ screw.velocity_at(part.twist_O(), part.grasp_O[None])[0]
        direction /= np.linalg.norm(direction)
        T_closed = _matrix(links[i].get_entity_pose())
        for _ in range(120):  # 0.5 s of a 20 N push at the handle, along the handle's initial motion
            moved = _matrix(links[i].get_entity_pose()) @ screw.inverse_transform(T_closed)
            links[i].add_force_at_point(20.0 * direction, moved[:3, :3] @ handle + moved[:3, 3])
            world.scene.step()
        q = world.part_joint_positions()
        assert q[i] > 0.05 * part.limits[1], (part.name, q)
        assert np.all(np.isfinite(q))
    slider = 3
    world.set_part_positions(np.zeros(4))
    handle = world.model.parts[slider].grasp_O + T_world_O[:3, 3]
    for _ in range(120):  # pull the sliding door straight out of the front: it must not move
        links[slider].add_force_at_point(np.array([20.0, 0, 0]), handle)
        world.scene.step()
    assert abs(world.part_joint_positions()[slider]) < 1e-3


FAMILY_SEEDS = [(name, seed) for name in sorted(objects.FAMILIES) for seed in (0, 1, 2)]


@pytest.mark.parametrize("name,seed", FAMILY_SEEDS)
def test_every_family_loads_with_consistent_ground_truth(sapien_ok, name, seed):
    spec = objects.random_object(seed, name)
    assert spec == objects.random_object(seed, name)  # the same seed, the same object
    model = objects.model(spec)
    T_world_O = np.eye(4)
    world = _world(model, T_world_O)
    for i, part in enumerate(model.parts):
        assert part.joint_type == spec.parts[i].joint_type and part.named_handle
        v = screw.velocity_at(part.twist_O(), part.grasp_O[None])[0]
        assert v[0] > -1e-9 and np.linalg.norm(v) > 0  # the handle moves out of the front or along it
        q = np.zeros(len(model.parts))
        world.set_part_positions(q)
        T0 = _matrix(world.part_links[i].get_entity_pose())
        q[i] = 0.5 * part.limits[1]
        world.set_part_positions(q)
        T1 = _matrix(world.part_links[i].get_entity_pose())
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
