"""Memory a long-running cell keeps from hoarding: glibc's heaps capped and trimmed (sim.native_memory), the same
scene restored instead of rebuilt (sim.world.restore)."""

from __future__ import annotations

import gc

import numpy as np
import pytest

from sim import native_memory
from sim.cell import Cell, CellConfig, SceneChoice
from sim.world import World


def _rss_mb() -> float:
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) / 1024 for line in status if line.startswith("VmRSS"))


def test_an_arena_cap_below_one_is_refused_with_the_reason():
    with pytest.raises(ValueError, match="at least 1 arena"):
        native_memory.limit_arenas(0)


@pytest.mark.skipif(not native_memory.GLIBC, reason="glibc's mallopt and malloc_trim only")
def test_the_pages_a_dropped_world_freed_go_back_to_the_system():
    """A world built and dropped leaves its freed pages in glibc's heaps; the trim returns them: the process is
    smaller after it than before (measured: 40-90 MB back on this machine)."""
    native_memory.limit_arenas()
    for _ in range(2):
        World().scene.step()
        gc.collect()
    before = _rss_mb()
    assert native_memory.give_back()
    assert _rss_mb() < before - 5.0


def test_the_cell_trims_the_heaps_each_time_it_loads_a_world(monkeypatch):
    trims = []
    monkeypatch.setattr(native_memory, "give_back", lambda: trims.append(1) or True)
    with Cell(CellConfig(scene=SceneChoice("cabinet", 0, 2), real_time=False, runs_dir=None)) as cell:
        assert cell.wait_idle(120)
        cell.reset().result(120)
        assert cell.wait_idle(120)
    assert len(trims) == 2  # the first world, and the reset's


def test_a_restored_world_is_the_world_as_built():
    """After a trial's worth of changes -- a door open, the arm moved, the clock and the noise run on -- the restored
    world matches a fresh one: parts closed, the robot where it waits, clock 0, the noise stream from its start."""
    from sim.world import restore

    fresh, used = World(), World()
    used.set_part_positions(np.full(len(used.model.parts), 0.3))
    used.command_joints(used.q_ready + 0.2)
    for _ in range(50):
        used.step()
    used.read_joints()
    restore(used)
    np.testing.assert_allclose(used.part_joint_positions(), 0.0, atol=1e-9)
    np.testing.assert_allclose(used.robot.get_qpos(), fresh.robot.get_qpos(), atol=1e-6)
    assert used.time == 0.0 and not used.grasping
    assert used.rng.bit_generator.state == fresh.rng.bit_generator.state


def test_the_cell_loads_the_cabinet_again_into_the_same_world():
    with Cell(CellConfig(scene=SceneChoice("cabinet", 0, 2), real_time=False, runs_dir=None)) as cell:
        assert cell.wait_idle(120)
        first = cell.world
        cell.reset(SceneChoice("cabinet", 0, 3)).result(120)
        assert cell.world is first  # another door of the same cabinet: restored, not rebuilt
        cell.reset(SceneChoice("cabinet", 1, 3)).result(120)
        assert cell.world is not first  # another seed: built afresh


def test_a_door_closer_put_on_during_a_trial_comes_off_with_the_restore():
    from sim.world import restore

    world = World()
    index = world.built.part_qpos_index[0]
    joint = world.object.get_active_joints()[index]
    joint.set_drive_property(400.0, 5.0)  # what sim.faults.SpringBack does: a spring toward closed
    restore(world)
    opening = np.zeros(len(world.model.parts))
    opening[0] = 0.5
    world.set_part_positions(opening)
    for _ in range(240):  # 1 s
        world.step()
    assert world.part_joint_positions()[0] > 0.45  # no spring pulls it shut
