"""The disk a trial records on: a trial is refused, before it moves or writes, when the runs directory's disk is
nearly full (pipeline.recording.episode.check_free_space, sim.trial.TrialRunner.run)."""

from __future__ import annotations

import shutil
from collections import namedtuple

import pytest

from pipeline.recording.episode import EPISODE_SUFFIX, MIN_FREE_MB, DiskSpaceError, check_free_space

Usage = namedtuple("Usage", "total used free")


def _free(monkeypatch, megabytes: float) -> list:
    """Make every disk report ``megabytes`` free; returns the paths asked about."""
    asked = []

    def disk_usage(path):
        asked.append(path)
        return Usage(10**12, 10**12 - int(megabytes * 1e6), int(megabytes * 1e6))

    monkeypatch.setattr(shutil, "disk_usage", disk_usage)
    return asked


def test_a_nearly_full_disk_is_refused_saying_how_full_and_what_to_do(tmp_path, monkeypatch):
    runs = tmp_path / "runs" / "today"  # not made yet: its nearest existing parent's disk counts
    asked = _free(monkeypatch, 50)
    with pytest.raises(DiskSpaceError) as refused:
        check_free_space(runs)
    assert str(refused.value) == (f"only 50 MB free on {runs} (the floor is {MIN_FREE_MB} MB): free space or point "
                                  "--runs-dir elsewhere")  # fmt: skip
    assert isinstance(refused.value, ValueError)  # the app reports it as a refused click
    assert asked == [tmp_path] and not runs.exists()
    _free(monkeypatch, MIN_FREE_MB + 1)
    check_free_space(runs)  # enough: no error


@pytest.mark.slow
def test_a_click_on_a_nearly_full_disk_is_refused_before_the_arm_moves(tmp_path, monkeypatch):
    """The app's path: a scripted click on the drawer with 50 MB free is refused (its Future raises the message the
    browser shows as "Click refused: ..."), no trial starts, nothing is recorded, and the cell serves on."""
    from pipeline.perception.click import ClickConfig
    from sim.cell import Cell, CellConfig, SceneChoice, TrialEnded
    from sim.trial import ClickAccepted

    runs = tmp_path / "runs"
    events = []
    config = CellConfig(scene=SceneChoice("cabinet", 0, 2), real_time=False, runs_dir=runs,
                        click=ClickConfig(prior="heuristic", segmenter="geometric"))  # fmt: skip
    with Cell(config, [events.append]) as cell:
        assert cell.wait_idle(120)
        _free(monkeypatch, 50)
        err = cell.click_handle(2).exception(timeout=300)
        assert isinstance(err, DiskSpaceError) and "only 50 MB free on" in str(err), err
        assert cell.wait_idle(120)
        q_after = cell.world.read_joints()
        assert abs(q_after - cell.world.q_ready).max() < 0.05  # the arm stayed parked
    assert not any(isinstance(e, ClickAccepted | TrialEnded) for e in events)  # no trial started
    assert not list(runs.glob(f"*{EPISODE_SUFFIX}"))  # nothing recorded


@pytest.mark.slow
def test_a_slow_episode_listing_never_stalls_the_stream(tmp_path, monkeypatch):
    """The episode list a trial's end asks for is made off the pusher thread: while a listing hangs on a slow disk
    the camera frames keep going out; requests made meanwhile give one more listing after it, never two at once."""
    import threading
    import time

    from app.browser import free_port, wait_until
    from app.origin import OriginGuard
    from app.server import OperatorApp
    from pipeline.perception.click import ClickConfig
    from pipeline.recording.episode import EpisodeIndex
    from sim.cell import CellConfig

    server = OriginGuard("127.0.0.1").serve(free_port(), verbose=False)
    config = CellConfig(runs_dir=tmp_path, real_time=False, click=ClickConfig(prior="heuristic", segmenter="geometric"))
    app = OperatorApp(server, config, token="s3cret-token")
    release, lock = threading.Event(), threading.Lock()
    entered, running, most = [], [0], [0]

    def slow_list(self):  # a disk that does not answer until released
        with lock:
            entered.append(threading.current_thread().name)
            running[0] += 1
            most[0] = max(most[0], running[0])
        release.wait(60)
        with lock:
            running[0] -= 1
        return []

    def trial_ended() -> None:  # what the cell's TrialEnded asks of the pusher
        with app._lock:
            app._inbox.episodes = True
        app._wake.set()

    try:
        assert app.cell.wait_idle(120)
        wait_until(lambda: app.frames_pushed > 0, 60, "the first camera frame")
        monkeypatch.setattr(EpisodeIndex, "list", slow_list)
        trial_ended()
        wait_until(lambda: entered, 10, "the episode listing to start")
        frames = app.frames_pushed
        time.sleep(2.0)
        assert app.frames_pushed > frames + 3, (frames, app.frames_pushed)  # still streaming
        trial_ended()
        trial_ended()
        time.sleep(0.5)
        assert len(entered) == 1 and "pusher" not in entered[0]
        release.set()
        wait_until(lambda: len(entered) == 2, 10, "the one listing the requests made meanwhile ask for")
        time.sleep(0.5)
        assert len(entered) == 2 and most[0] == 1
    finally:
        release.set()
        app.shutdown()
        server.stop()
