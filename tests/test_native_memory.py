"""glibc's heaps (sim.native_memory): capped, and trimmed after every world a cell drops."""

from __future__ import annotations

import gc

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
