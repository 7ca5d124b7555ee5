"""Episodes (pipeline.recording.episode): recorded as trials run, lost by no crash, replayed to the same estimates."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline import screw
from pipeline.estimation.estimator import ArticulationEstimator
from pipeline.recording.episode import (
    EpisodeWriter,
    EstimatorJournal,
    list_episodes,
    new_episode_path,
    read_episode,
    replay,
)

ROOT = Path(__file__).resolve().parent.parent


def test_events_round_trip_and_a_torn_last_line_is_skipped(tmp_path):
    path = new_episode_path(tmp_path, "cabinet door/2 (test)")
    assert path.name.endswith("_cabinet-door-2-test.episode.jsonl")
    with EpisodeWriter(path, label="t") as episode:
        episode.write("kinematic", T_world_ee=np.eye(4), value=np.float32(1.5))
        episode.write("sample", wrench=np.array([np.nan, 1.0]), force=float("inf"))
    ep = read_episode(path)
    assert [e["event"] for e in ep.events] == ["start", "kinematic", "sample"] and not ep.torn
    assert ep.events[1]["T_world_ee"] == np.eye(4).tolist() and ep.events[1]["value"] == 1.5
    assert ep.events[2]["wrench"] == [None, 1.0] and ep.events[2]["force"] is None
    assert ep.end is None  # no end event: interrupted
    with open(path, "a") as f:
        f.write('{"event": "sample", "q": [0.1, 0.')  # the process died mid-write
    ep = read_episode(path)
    assert ep.torn and len(ep.events) == 3
    with pytest.raises(FileExistsError):  # never overwrites an episode
        EpisodeWriter(path)


def test_damaged_and_foreign_files_say_which_file(tmp_path):
    damaged = tmp_path / "a.episode.jsonl"
    with EpisodeWriter(damaged) as episode:
        episode.write("x")
    damaged.write_text(damaged.read_text().replace('"x"', "{{{") + '{"event": "end"}\n')
    with pytest.raises(ValueError, match="a.episode.jsonl line 2"):
        read_episode(damaged)
    foreign = tmp_path / "b.episode.jsonl"
    foreign.write_text('{"hello": 1}\n')
    with pytest.raises(ValueError, match="b.episode.jsonl is not an Ajar episode"):
        read_episode(foreign)
    not_object = tmp_path / "c.episode.jsonl"
    not_object.write_text("[1, 2]\n")  # JSON, but not an object
    (tmp_path / "d.episode.jsonl").symlink_to(tmp_path / "gone")  # a dangling link
    (tmp_path / "e.episode.jsonl").write_bytes(b"\xff\xfe\x00")  # not text
    os.mkfifo(tmp_path / "f.episode.jsonl")  # reading it would block the listing for good
    (tmp_path / "g.episode.jsonl").symlink_to("/dev/zero")  # reading it would fill memory
    with EpisodeWriter(tmp_path / "real.jsonl") as episode:
        episode.write("end", success=True)
    (tmp_path / "h.episode.jsonl").symlink_to(tmp_path / "real.jsonl")  # a link, even to an episode
    listed = {i.path.name: (i.outcome, i.reason) for i in list_episodes(tmp_path)}
    # the listing reads the first and the last line only: a's damaged middle line is the replay's to find
    assert {name: outcome for name, (outcome, _) in listed.items()} == {
        "a.episode.jsonl": "failed",
        **{f"{name}.episode.jsonl": "unreadable" for name in "bcdefgh"},
    }
    assert "not a regular file" in listed["f.episode.jsonl"][1]
    assert "symbolic link" in listed["g.episode.jsonl"][1]


def test_the_episode_index_reads_a_file_once_and_prune_keeps_the_newest(tmp_path, monkeypatch):
    import os

    from pipeline.recording import episode as episode_module
    from pipeline.recording.episode import EpisodeIndex, prune_episodes

    for k in range(5):
        with EpisodeWriter(tmp_path / f"{k}.episode.jsonl", label=f"trial {k}") as writer:
            writer.write("end", success=k % 2 == 0, reason="r")
        os.utime(tmp_path / f"{k}.episode.jsonl", (1000 + k, 1000 + k))
    index = EpisodeIndex(tmp_path)
    assert [i.outcome for i in index.list()] == ["succeeded", "failed", "succeeded", "failed", "succeeded"][::-1]
    reads = []
    real = episode_module.episode_info
    monkeypatch.setattr(episode_module, "episode_info", lambda path: reads.append(path) or real(path))
    assert len(index.list()) == 5 and reads == []  # nothing changed: nothing read
    with open(tmp_path / "3.episode.jsonl", "a") as f:
        f.write('{"event": "note"}\n')
    assert len(index.list()) == 5 and [p.name for p in reads] == ["3.episode.jsonl"]
    (tmp_path / "1.episode.jsonl").unlink()
    assert len(index.list()) == 4
    assert prune_episodes(tmp_path, keep=2) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["3.episode.jsonl", "4.episode.jsonl"]
    with pytest.raises(ValueError, match="keep"):
        prune_episodes(tmp_path, keep=-1)


def _bytes_read() -> int:
    """Bytes this process has read through read(2) and its kin so far (Linux's /proc/self/io rchar)."""
    for line in Path("/proc/self/io").read_text().splitlines():
        if line.startswith("rchar:"):
            return int(line.split()[1])
    raise AssertionError("/proc/self/io has no rchar line")


def test_a_listing_reads_an_episode_s_first_and_last_lines_only(tmp_path):
    """A 20 MB episode is listed (outcome, label, events) from a few kB of it; an interrupted one, whose end the
    listing cannot read, counts its events; a torn last line is skipped as read_episode skips it."""
    from pipeline.recording.episode import episode_info

    path = tmp_path / "long.episode.jsonl"
    with EpisodeWriter(path, label="a long trial") as writer:
        for k in range(20_000):
            writer.write("sample", t=k * 0.01, q=np.full(7, 0.123456789), wrench=np.full(6, 1.5), pad="x" * 800)
        writer.write("end", success=True, reason="opened")
    assert path.stat().st_size > 20e6
    before = _bytes_read()
    info = episode_info(path)
    read = _bytes_read() - before
    assert (info.outcome, info.label, info.reason, info.events) == ("succeeded", "a long trial", "opened", 20_002)
    assert read < 200_000, f"the listing read {read} bytes of a {path.stat().st_size} byte episode"
    assert info.events == len(read_episode(path).events)

    cut = tmp_path / "cut.episode.jsonl"
    with EpisodeWriter(cut, label="cut") as writer:
        for k in range(3):
            writer.write("sample", t=k * 0.01)
    with open(cut, "a") as f:
        f.write('{"event": "sample", "q": [0.1, 0.')  # the process died mid-write
    info = episode_info(cut)
    assert (info.outcome, info.events) == ("interrupted", len(read_episode(cut).events)) == ("interrupted", 4)
    with open(cut, "a") as f:
        f.write('2]}\n{"event": "end", "success": false, "reason": "r"}')  # whole, no newline after the end
    info = episode_info(cut)
    assert (info.outcome, info.reason, info.events) == ("failed", "r", len(read_episode(cut).events)) == (
        "failed", "r", 6)  # fmt: skip
    cut.write_bytes(cut.read_bytes() + b"\n{{{\n")  # a damaged last line (newline-terminated: not a torn one)
    assert episode_info(cut).outcome == "unreadable" and "last line" in episode_info(cut).reason


def test_a_rollback_is_the_estimator_as_it_was_before_the_dropped_measurements():
    """EstimatorJournal.rollback(k): the estimator comes back as it was after its k-th measurement (its history of
    solves re-run, so its incremental state too): the next solve gives the estimate it gave then."""
    rng = np.random.default_rng(0)
    T_world_base = np.eye(4)
    T_world_base[:3, 3] = [0.7, 0.1, 0.5]
    xi = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    xi[:3] = -np.cross(xi[3:], [0.0, -0.3, 0.0])  # hinge 0.3 m to the side of the grasp
    events: list[tuple[str, dict]] = []
    journal = EstimatorJournal(T_world_base, sink=lambda kind, **f: events.append((kind, f)))
    then = []
    for th in np.linspace(0.01, 0.3, 12):
        journal.add_kinematic(T_world_base @ screw.exp(xi, th) @ screw.exp(rng.normal(0, 1e-4, 6), 1.0))
        then.append(journal.solve())
    for _ in range(3):  # the hand slides 1 cm a step along the pull: not the part's motion
        journal.add_kinematic(journal.estimator._T_world_ee[-1] @ screw.exp(np.r_[0.01, 0.0, 0.0, 0, 0, 0], 1.0))
        journal.solve()
    journal.rollback(12)
    assert journal.num_kinematic == 12
    np.testing.assert_allclose(journal.solve().twist, then[-1].twist, atol=1e-9)
    assert [k for k, _ in events].count("rollback") == 1
    with pytest.raises(ValueError, match="keep_kinematic"):
        journal.rollback(13)
    fresh = ArticulationEstimator(T_world_base)  # what a batch rebuild would do instead: the same joint here
    for kind, fields in events[1:]:
        if kind == "kinematic" and fresh.num_kinematic < 12:
            fresh.add_kinematic(fields["T_world_ee"])
    assert np.degrees(np.arccos(abs(fresh.solve().twist[3:] @ then[-1].twist[3:]))) < 1.0


@pytest.mark.slow
def test_a_recorded_trial_replays_to_the_same_estimates(tmp_path):
    """The drawer of the cabinet, recorded: every estimate the controller made comes back from the episode's
    measurements, the robot was sampled, and the episode closes with the scored outcome."""
    from sim import objects
    from sim.trial import TrialConfig, run_trial

    outcome = run_trial(objects.ambiguous_cabinet(), 2, 0, config=TrialConfig(runs_dir=tmp_path))
    (info,) = list_episodes(tmp_path)
    assert info.outcome == ("succeeded" if outcome.success else "failed") and outcome.success
    ep = read_episode(info.path)
    assert ep.end["opened"] == pytest.approx(outcome.opened_fraction)
    assert len(ep.of("kinematic")) == outcome.result.log[-1].kinematic_measurements
    assert len(ep.of("sample")) > 100 and {e["state"] for e in ep.of("state")} >= {"approach", "pull", "close"}
    report = replay(ep)
    assert report.reproduced, report
    trial_solves = [e for e in ep.of("solve") if e["stream"] == "trial"]
    assert len(report.replayed) == len(trial_solves) == len([r for r in outcome.result.log]) - 1  # minus preview
    np.testing.assert_array_equal(report.replayed[-1].twist, outcome.result.estimate.twist)


@pytest.mark.slow
def test_killing_the_process_mid_trial_loses_at_most_the_last_event(tmp_path):
    """kill -9 while a trial is opening: the episode is still there, listed as interrupted, and what it recorded
    replays to the estimates the controller had made."""
    code = (
        "from pathlib import Path; from sim import objects; from sim.trial import TrialConfig, run_trial; "
        f"run_trial(objects.ambiguous_cabinet(), 0, 1, config=TrialConfig(runs_dir=Path({str(tmp_path)!r})))"
    )
    process = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            files = list(tmp_path.glob("*.episode.jsonl"))
            if files and files[0].read_text().count('"event": "kinematic"') >= 30:
                break
            assert process.poll() is None, "the trial ended before it could be killed"
            time.sleep(0.2)
        else:
            pytest.fail("the trial never reached 30 kinematic measurements")
        os.kill(process.pid, signal.SIGKILL)
        process.wait(10)
    finally:
        if process.poll() is None:
            process.kill()
    (info,) = list_episodes(tmp_path)
    assert info.outcome == "interrupted"
    ep = read_episode(info.path)
    assert len(ep.of("kinematic")) >= 30
    report = replay(ep)
    assert report.reproduced and report.solves >= 30
    json.dumps(ep.start)  # the start event is plain JSON
