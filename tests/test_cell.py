"""The simulated cell (sim.cell): its typed events, in the order they happen, and the stream staged off the physics."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.control.states import TrialState
from sim import objects
from sim.cell import (
    Cell,
    CellConfig,
    CellState,
    EstimateUpdated,
    Message,
    SceneChoice,
    SceneLoaded,
    Snapshot,
    StateChanged,
    TrialEnded,
)
from sim.trial import ClickAccepted
from sim.world import World


def test_a_staged_picture_is_the_scene_when_staged_and_gives_way_to_a_newer_one():
    world = World(objects.model(objects.ambiguous_cabinet()))
    ticket = world.camera.stage(0.5)
    frame = world.camera.collect(ticket, depth=True)
    assert frame.rgb.shape == (240, 320, 3) and (frame.depth > 0).mean() > 0.5
    np.testing.assert_allclose(frame.intrinsics[0, 0], 0.5 * world.config.camera.fx)
    ticket = world.camera.stage(0.5)
    world.read_camera()  # a click's picture (another camera) replaces the staged one
    assert world.camera.collect(ticket, depth=False) is None
    ticket = world.camera.stage(0.5)
    colour = world.camera.collect(ticket, depth=False)
    assert colour.shape == (240, 320, 3) and colour.dtype == np.uint8


@pytest.mark.slow
def test_the_cell_emits_typed_events_in_the_order_they_happen():
    """A scripted click on the drawer, unpaced: the scene loads, snapshots stream, the click is segmented and
    accepted, estimates follow and every state of the trial is announced through to SUCCEEDED, the trial ends scored,
    and the cell is idle again; every snapshot carries a picture and the state at its instant."""
    events = []
    with Cell(CellConfig(scene=SceneChoice("cabinet", 0, 2), real_time=False, runs_dir=None), [events.append]) as cell:
        assert cell.wait_idle(120)
        outcome = cell.run_click(handle=2)
        assert cell.wait_idle(120)
    kinds = [type(e) for e in events]
    first = {kind: kinds.index(kind) for kind in (SceneLoaded, Snapshot, ClickAccepted, EstimateUpdated, TrialEnded)}
    assert first[SceneLoaded] < first[Snapshot] < first[ClickAccepted] < first[EstimateUpdated] < first[TrialEnded]
    assert Message in kinds
    states = [e.state for e in events if isinstance(e, StateChanged)]
    assert states[0] is CellState.LOADING and states[-1] is CellState.IDLE, states
    trial = [s for s in states if isinstance(s, TrialState)]
    assert trial == [
        TrialState.APPROACH,
        TrialState.GRASP,
        TrialState.PULL,
        TrialState.CLOSE,
        TrialState.RELEASE,
        TrialState.SUCCEEDED,
    ], trial  # every change of the trial's state, none skipped
    assert states.index(CellState.SEGMENTING) < states.index(TrialState.APPROACH)
    ended = [e for e in events if isinstance(e, TrialEnded)]
    assert len(ended) == 1 and ended[0].outcome is outcome and outcome.success
    snapshots = [e for e in events if isinstance(e, Snapshot)]
    assert all(s.rgb.ndim == 3 and s.rgb.size > 0 for s in snapshots)
    assert any(s.state is TrialState.PULL for s in snapshots)
    assert all(b.time >= a.time for a, b in zip(snapshots, snapshots[1:], strict=False))


def test_the_cells_stance_cache_keeps_the_recently_used_scenes_only():
    """A client picking seed after seed does not grow the cell's stance cache without bound; a scene used again
    stays, the least recently used goes."""
    from sim.cell import _Recent

    recent = _Recent(3)
    for seed in range(3):
        recent.put(("oven", seed), f"stance {seed}")
    assert recent.get(("oven", 0)) == "stance 0"  # used again: now the newest
    for seed in range(3, 1000):
        recent.put(("oven", seed), f"stance {seed}")
        if seed == 3:
            assert recent.get(("oven", 0)) == "stance 0" and recent.get(("oven", 1)) is None
    assert len(recent) == 3 and recent.get(("oven", 999)) == "stance 999" and recent.get(("oven", 0)) is None
