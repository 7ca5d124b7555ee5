"""Dry friction, return springs and catches (sim.loads): what a part resists with, known to the newton."""

from __future__ import annotations

import numpy as np
import pytest

from sim import loads, objects
from sim.loads import PartLoad
from sim.world import World


def _world_with_torque(size: float, load: str, extra: float, monkeypatch) -> World:
    """A world whose part gets ``extra`` [N m or N] toward opening on top of its load every step."""
    world = World(objects.model(objects.resisting_object(size, load, "left", 0)))
    part = world.model.parts[0]
    plain = loads.joint_forces
    monkeypatch.setattr(loads, "joint_forces", lambda q, v, p: plain(q, v, p) + np.array([extra * part.direction]))
    return world


def _opening_after(world: World, steps: int = 60) -> float:
    for _ in range(steps):
        world.step()
    return world.model.parts[0].opening(float(world.object.get_qpos()[0]))


@pytest.mark.parametrize("factor, moves", [(0.5, False), (2.5, True)])
def test_dry_friction_holds_a_part_below_it_and_gives_way_above(factor, moves, monkeypatch):
    load = objects.model(objects.resisting_object(0.2, "light", "left", 0)).parts[0].load
    world = _world_with_torque(0.2, "light", factor * load.coulomb, monkeypatch)
    opened = _opening_after(world)
    assert (opened > 0.05) if moves else (opened < 1e-4), opened


@pytest.mark.parametrize("factor, moves", [(0.7, False), (1.6, True)])
def test_a_catch_holds_the_door_shut_until_pulled_past_its_force(factor, moves, monkeypatch):
    part = objects.model(objects.resisting_object(0.4, "catch", "left", 0)).parts[0]
    world = _world_with_torque(0.4, "catch", factor * (part.load.catch + part.load.coulomb), monkeypatch)
    opened = _opening_after(world, 120)
    assert (opened > 0.2) if moves else (opened < part.load.catch_travel), opened


def test_a_return_spring_shuts_a_door_left_open():
    world = World(objects.model(objects.resisting_object(0.4, "spring", "right", 0)))
    part = world.model.parts[0]
    world.object.set_qpos(np.array([part.file_q(1.0)]))
    assert _opening_after(world, 480) < 0.05  # 2 s


def test_the_needed_force_adds_friction_damping_and_what_holds_the_part_shut():
    load = PartLoad(coulomb=1.0, spring=4.0, preload=2.0, catch=10.0, catch_travel=0.01)
    # opening to 1: the catch (10) at the start beats the spring's 2 + 4 = 6 at the end; + friction + damping 0.5
    assert load.needed(1.0, damping=5.0, speed=0.1, closing_speed=0.2) == pytest.approx(11.5)
    spring_only = PartLoad(coulomb=1.0, spring=20.0, preload=2.0)
    assert spring_only.needed(1.0, damping=0.0, speed=0.1, closing_speed=0.1) == pytest.approx(23.0)
    with pytest.raises(ValueError, match="coulomb"):
        PartLoad(coulomb=-1.0)
