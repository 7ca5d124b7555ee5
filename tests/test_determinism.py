"""The same trial in two fresh processes records the same episode, wall-clock times aside (docs/determinism.md)."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.recording.episode import EpisodeWriter, episode_difference, read_episode

ROOT = Path(__file__).resolve().parent.parent


def test_the_ik_runs_proxsuites_portable_build():
    """Its AVX2 and AVX-512 builds gave two answers to one QP, alternating between fresh solver instances."""
    from pipeline.control import motion
    from pipeline.control.qp import PORTABLE

    assert motion.proxsuite._submodule.__name__ == PORTABLE
    assert motion.proxsuite.proxqp.dense.QP is not None


def _episode(path: Path, q_cmd: list[float]) -> Path:
    with EpisodeWriter(path, label="t") as episode:
        episode.write("sample", t=0.5, q_cmd=q_cmd, wrench=[0.0, 1.0])
        episode.write("end", outcome="success")
    return path


def test_episodes_differ_in_their_last_bit_not_in_their_wall_clock(tmp_path):
    a = _episode(tmp_path / "a.episode.jsonl", [0.1, 0.2])
    b = _episode(tmp_path / "b.episode.jsonl", [0.1, 0.2])  # written later: every "wall" differs
    assert read_episode(a).events[0]["wall"] != read_episode(b).events[0]["wall"]
    assert episode_difference(a, b) is None
    c = _episode(tmp_path / "c.episode.jsonl", [0.1, math.nextafter(0.2, 1.0)])  # one unit in the last place
    assert episode_difference(a, c) == "event 1 (sample, t = 0.5 s).q_cmd[1]: 0.2 against 0.20000000000000004"
    short = tmp_path / "d.episode.jsonl"
    with EpisodeWriter(short, label="t") as episode:
        episode.write("sample", t=0.5, q_cmd=[0.1, 0.2], wrench=[0.0, 1.0])
    assert episode_difference(a, short) == "3 events against 2: the first 2 agree"


@pytest.mark.slow
def test_one_trial_in_two_fresh_processes_records_the_same_episode(tmp_path):
    """The cabinet's top-left door (seed 0, the network prior, the mobile robot): before the IK ran proxsuite's
    portable build, its commanded joints differed by 1e-15 from the approach on, and the axis error in the 4th
    digit. ``ajar diff`` says where two episodes first differ."""
    episodes = []
    for run in ("first", "second"):
        runs = tmp_path / run
        command = [sys.executable, "-m", "app.cli", "open", "--door", "0", "--seed", "0", "--runs-dir", str(runs)]
        done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr[-2000:]
        (episode,) = runs.glob("*.episode.jsonl")
        episodes.append(episode)
    diff = subprocess.run([sys.executable, "-m", "app.cli", "diff", *map(str, episodes)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert diff.returncode == 0, diff.stdout + diff.stderr
    assert read_episode(episodes[0]).end["success"] is True
