"""Episodes: every trial recorded as it happens, and replayed.

An episode is one JSON-Lines file under a runs directory: one event per line, written and flushed the moment it
happens, so a process killed mid-trial (kill -9, a crash, a power cut after the OS wrote its cache) loses at most
the event it was writing. A torn last line is skipped on reading. Events (``"event"`` names the kind, ``"wall"``
is the wall-clock time [s since the epoch], ``"t"`` the robot time [s] since the trial started: every event of a
trial has it but the start event, which is at t = 0 (episodes before 2026-12-25 lack it on the estimator's events))::

    start        what was asked: the scene, the click, the configuration (written by whoever runs the trial)
    estimator    an estimator was made: its stream ("preview": vision alone at the planned grasp, "trial"),
                 T_world_base (4, 4), EstimatorConfig
    affordance   the vision prior it was given: points, flow, std (N, 3) [m], world frame
    force        a force factor: force (3,) [N], contact point (3,) [m], one_sided
    kinematic    a kinematic measurement: T_world_ee (4, 4) (in the first grasp frame, as the estimator gets it)
    solve        a solve's result: twist (6,), covariance (6, 6) (the graph's marginal), band_covariance (6, 6)
                 (the calibrated band, pipeline.estimation.band), joint type, theta
    rollback     the estimator was rebuilt from its inputs, keeping the first ``keep_kinematic`` measurements
                 (the controller found the grasp had slipped: the measurements after the slip are not the part's)
    stance       a mobile base chose where to park (pipeline.control.stance): q_base (4,), reach, clear
    sample       the robot, every few control periods: measured joints q (dof,) [rad, m] (7; 11 on a mobile base,
                 its x, y, yaw, lift first), commanded q_cmd (dof,), the wrist wrench (6,) in the world frame,
                 the hand position p (3,) [m] and its rotation R_world_ee (3, 3) (episodes before 2026-12-18 lack
                 R_world_ee)
    gripper      closed (held: bool) or opened
    state        the controller's state changed
    slip         the controller detected a slip (why, and where it re-grasps)
    result       the controller's result: outcome, reason, failure, forces, times
    end          the trial is over: the outcome as scored by whoever ran it, and ``events``: how many events the
                 file holds, this one included (the writer adds it, so a listing reads the first and the last line
                 only; episodes before 2026-12-25 lack it)

:func:`replay` feeds an episode's estimator events into fresh estimators and compares every solve with the
recorded one: the estimator is deterministic, so an episode reproduces its estimates to the last bit.
:func:`episode_difference` compares two whole episodes (wall-clock times aside): the same trial run in two fresh
processes records the same file (docs/determinism.md).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import logging
import math
import os
import re
import shutil
import stat
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.estimation.estimator import ArticulationEstimate, EstimatorConfig
from pipeline.estimation.journal import EstimatorJournal, Sink
from pipeline.robot_interface import RobotDecorator, RobotInterface

log = logging.getLogger("ajar.episode")
EPISODE_SUFFIX = ".episode.jsonl"
FORMAT = "ajar-episode/1"
MIN_FREE_MB = 200
"""[MB] a trial is refused (:func:`check_free_space`) when the runs directory's disk has less free: an episode is
3-10 MB with the camera (pipeline.recording.camera), and a full disk fails every program on it."""
# A Sink (pipeline.estimation.journal) is ``sink(event: str, **fields)``: where recorded events go, e.g. an
# EpisodeWriter.write.


def _jsonable(value):
    """json.dumps' fallback: arrays as nested lists, numpy scalars as numbers, enums as their value."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, Path):
        return str(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    raise TypeError(f"cannot record a {type(value).__name__} in an episode")


class EpisodeWriter:
    """Appends events to one episode file, each flushed to the OS as it is written. Never overwrites a file."""

    def __init__(self, path: Path, **start_fields) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "x", encoding="utf-8")  # noqa: SIM115 -- kept open for the trial's events
        self.events = 0
        """Events written so far."""
        self.clock: Callable[[], float] | None = None
        """The robot's clock [s] (say RecordingRobot.now): an event written without ``t`` is stamped with it, so
        every event of a trial (the estimator's too) carries the robot time; None: events keep what they give."""
        self.write("start", format=FORMAT, **start_fields)
        log.info("recording episode %s", self.path)

    def write(self, event: str, **fields) -> None:
        """One event. NaN and infinite numbers are written as null (JSON has none). The ``end`` event gets
        ``events``, the file's count of events with it (what a listing shows, read from the last line)."""
        if self._file.closed:
            raise ValueError(f"episode {self.path} is closed; start a new one")
        record = {"event": event, "wall": time.time(), **fields}
        if "t" not in record and self.clock is not None:
            record["t"] = self.clock()
        if event == "end":
            record["events"] = self.events + 1
        line = json.dumps(_finite(record), default=_jsonable, allow_nan=False)
        self._file.write(line + "\n")
        self._file.flush()
        self.events += 1

    def close(self) -> None:
        if not self._file.closed:
            os.fsync(self._file.fileno())
            self._file.close()

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _finite(value):
    """``value`` with non-finite floats (also inside arrays and dataclasses) replaced by None."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _finite(dataclasses.asdict(value))
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, np.ndarray) and value.dtype.kind == "f" and not np.isfinite(value).all():
        return [_finite(v) for v in value.tolist()] if value.ndim else None
    if isinstance(value, list):
        return [_finite(v) for v in value]
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return [_finite(v) for v in value]
    return value


def new_episode_path(runs_dir: Path, label: str) -> Path:
    """A fresh file name under ``runs_dir``: the UTC start time, then ``label`` (letters, digits, -, _ kept)."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime()) + f"-{time.time_ns() % 1_000_000_000:09d}"
    safe = re.sub(r"[^A-Za-z0-9_-]+", "-", label).strip("-")[:60] or "trial"
    return Path(runs_dir) / f"{stamp}_{safe}{EPISODE_SUFFIX}"


@dataclass(frozen=True)
class Episode:
    path: Path
    events: list[dict]
    torn: bool
    """The last line was cut off mid-write (the process died while writing it); it is not in ``events``."""

    @property
    def start(self) -> dict:
        return self.events[0]

    @property
    def end(self) -> dict | None:
        """The closing event, or None for an episode that was interrupted."""
        return self.events[-1] if self.events[-1]["event"] == "end" else None

    def of(self, kind: str) -> list[dict]:
        return [e for e in self.events if e["event"] == kind]


def read_episode(path: Path) -> Episode:
    """Read an episode file. Raises ValueError naming the file if it is not one (a torn last line is fine)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"cannot read episode {path}: {err}") from err
    lines = text.split("\n")
    events, torn = [], False
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            event = json.loads(line)
            if not isinstance(event, dict):
                raise json.JSONDecodeError(f"an event is a JSON object, not {type(event).__name__}", line, 0)
            events.append(event)
        except json.JSONDecodeError as err:
            if number >= len(lines) - 1 and not text.endswith("\n"):  # the last line, cut off mid-write
                torn = True
                continue
            if not events:
                raise ValueError(f"{path} is not an Ajar episode (its first line is not JSON)") from err
            raise ValueError(f"{path} line {number} is not an episode event ({err}); the file is damaged") from err
    if not events or events[0].get("event") != "start" or events[0].get("format") != FORMAT:
        raise ValueError(f"{path} is not an Ajar episode (its first line must be a {FORMAT} start event)")
    return Episode(path, events, torn)


@dataclass(frozen=True)
class EpisodeInfo:
    """One line of an episode listing."""

    path: Path
    started: float
    """[s since the epoch]"""
    label: str
    outcome: str
    """"succeeded", "failed", "interrupted" (no end event: the process stopped mid-trial) or "unreadable" (not a
    readable episode: ``reason`` says why)."""
    reason: str
    events: int


LIST_MAX_BYTES = 64 * 1024 * 1024
"""[bytes] a listing takes an episode file up to this size (a trial's is 3-10 MB, 25 MB at the 90 s timeout); a
larger one is listed as unreadable."""
HEAD_MAX_BYTES = 1024 * 1024
"""[bytes] the longest first line (the start event) a listing reads."""
TAIL_BYTES = 64 * 1024
"""[bytes] what a listing reads first from a file's end for its last line (more when that line is longer)."""


def _open_listable(path: Path):
    """``path`` opened for reading (binary), and its size [bytes]; ValueError unless it is a regular file (not a
    link, a FIFO, a device) of at most LIST_MAX_BYTES: a FIFO named like an episode froze the listing, a link to
    /dev/zero filled memory. Checked on the file opened (without following a link, without waiting on a FIFO), so
    a file swapped after a look is caught too."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOFOLLOW | getattr(os, "O_NOCTTY", 0))
    except OSError as err:
        try:
            linked = stat.S_ISLNK(path.lstat().st_mode)
        except OSError:
            linked = False
        if linked:
            raise ValueError(f"{path} is a symbolic link: only regular files are listed as episodes") from err
        raise ValueError(f"cannot read episode {path}: {err}") from err
    f = os.fdopen(fd, "rb")
    try:
        info = os.fstat(fd)
        _check_listable(path, info)
    except BaseException:
        f.close()
        raise
    return f, info.st_size


def _check_listable(path: Path, info: os.stat_result) -> None:
    """ValueError unless ``info`` (the opened file's) is a regular file's of at most LIST_MAX_BYTES."""
    if not stat.S_ISREG(info.st_mode):
        raise ValueError(f"{path} is not a regular file: only regular files are listed as episodes")
    if info.st_size > LIST_MAX_BYTES:
        raise ValueError(f"{path} is {info.st_size / 1e6:.0f} MB, over the {LIST_MAX_BYTES / 1e6:.0f} MB an episode "
                         "listing reads")  # fmt: skip


def _event_of(line: bytes, path: Path, which: str) -> dict:
    """One line's event; ValueError naming the file and the line (``which``) when it is not one."""
    try:
        event = json.loads(line)
    except ValueError as err:  # JSONDecodeError, UnicodeDecodeError
        raise ValueError(f"{path}: its {which} line is not an episode event ({err})") from err
    if not isinstance(event, dict):
        raise ValueError(f"{path}: its {which} line is not an episode event (a JSON object)")
    return event


def _last_event(f, path: Path, begin: int, size: int) -> tuple[dict | None, bool]:
    """(the last whole event in ``f`` between byte ``begin`` (the second line's start) and ``size`` or None, whether
    it ends the file without a newline): read from the end, TAIL_BYTES first. A torn last line is skipped, as
    :func:`read_episode` skips it."""
    block = TAIL_BYTES
    while True:
        at = max(begin, size - block)
        f.seek(at)
        *lines, fragment = f.read(size - at).split(b"\n")
        if fragment.strip():  # no newline after it: a whole event written without one, or torn mid-write
            try:
                return _event_of(fragment, path, "last"), True
            except ValueError:
                pass  # torn: the line before it is the last event
        whole = lines[1:] if at > begin else lines  # the first may be the tail of a longer line
        for line in reversed(whole):
            if line.strip():
                return _event_of(line, path, "last"), False
        if at == begin:
            return None, False
        block *= 8


def _count_events(f) -> int:
    """The lines in ``f`` that end with a newline (every event but an unterminated last one), counted in blocks."""
    f.seek(0)
    count = 0
    while block := f.read(1024 * 1024):
        count += block.count(b"\n")
    return count


def episode_info(path: Path) -> EpisodeInfo:
    """One episode's listing line, from its first line (the start) and its last (the end, if it ended): the lines
    between are not read. Any file that is not a readable episode (not one, its first or last line damaged, a link,
    a FIFO or another file that is not regular, over LIST_MAX_BYTES, unreadable) is an "unreadable" line saying why
    -- never an error, and never a read that blocks. A damaged line in the middle is :func:`read_episode`'s to find
    (a replay)."""
    try:
        f, size = _open_listable(path)
        with f:
            head = f.readline(HEAD_MAX_BYTES + 1)
            if len(head) > HEAD_MAX_BYTES:
                raise ValueError(f"{path} is not an Ajar episode (its first line is over {HEAD_MAX_BYTES} bytes)")
            try:
                start = _event_of(head, path, "first")
            except ValueError as err:
                raise ValueError(f"{path} is not an Ajar episode (its first line is not a JSON event)") from err
            if start.get("event") != "start" or start.get("format") != FORMAT:
                raise ValueError(f"{path} is not an Ajar episode (its first line must be a {FORMAT} start event)")
            last, unterminated = _last_event(f, path, len(head), size)
            end = last if last is not None and last.get("event") == "end" else None
            events = end.get("events") if end is not None else None
            if not (isinstance(events, int) and not isinstance(events, bool) and 0 < events <= size):
                events = _count_events(f) + unterminated  # an episode that did not end, or one from before the count
        outcome = "interrupted" if end is None else ("succeeded" if end.get("success") else "failed")
        reason = "" if end is None else str(end.get("reason", ""))
        return EpisodeInfo(path, float(start["wall"]), str(start.get("label", path.name)), outcome, reason,
                           events)  # fmt: skip
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        try:
            started = path.stat().st_mtime
        except OSError:
            started = 0.0
        return EpisodeInfo(path, started, path.name, "unreadable", f"{type(err).__name__}: {err}", 0)


def list_episodes(runs_dir: Path) -> list[EpisodeInfo]:
    """The episodes under ``runs_dir``, newest first. A file that cannot be read is listed as "unreadable" with the
    reason, not skipped (:func:`episode_info`); reads every file's first and last lines (:class:`EpisodeIndex`
    reads each once)."""
    return sorted((episode_info(path) for path in Path(runs_dir).glob(f"*{EPISODE_SUFFIX}")),
                  key=lambda i: i.started, reverse=True)  # fmt: skip


class DiskSpaceError(ValueError):
    """The runs directory's disk is too full to record a trial; the message says how full and what to do. A
    ValueError: the app reports it as a refused click."""


def check_free_space(runs_dir: Path, floor_mb: float = MIN_FREE_MB) -> None:
    """DiskSpaceError when the disk holding ``runs_dir`` (or, before it is made, its nearest existing parent) has
    less than ``floor_mb`` [MB] free. A disk whose free space cannot be read is let through (logged): the episode's
    own writes say what is wrong with it."""
    where = Path(runs_dir)
    while not where.exists() and where.parent != where:
        where = where.parent
    try:
        free_mb = shutil.disk_usage(where).free / 1e6
    except OSError as err:
        log.warning("cannot read the free space on %s (%s): recording anyway", runs_dir, err)
        return
    if free_mb < floor_mb:
        raise DiskSpaceError(f"only {free_mb:.0f} MB free on {runs_dir} (the floor is {floor_mb:.0f} MB): free "
                             "space or point --runs-dir elsewhere")  # fmt: skip


class EpisodeIndex:
    """The episode listing of a runs directory, kept up to date cheaply: a file is read again only when its size or
    modification time changed, so listing 5000 episodes after each trial reads one file."""

    def __init__(self, runs_dir: Path) -> None:
        self.runs_dir = Path(runs_dir)
        self._infos: dict[Path, tuple[tuple[int, int], EpisodeInfo]] = {}

    def list(self) -> list[EpisodeInfo]:
        """Newest first (as :func:`list_episodes`)."""
        if not self.runs_dir.is_dir():
            self._infos.clear()
            return []
        seen = {}
        for path in self.runs_dir.glob(f"*{EPISODE_SUFFIX}"):
            try:
                stat = path.stat()
                key = (stat.st_mtime_ns, stat.st_size)
            except OSError:  # a dangling link, a file removed meanwhile
                key = (-1, -1)
            cached = self._infos.get(path)
            seen[path] = cached if cached is not None and cached[0] == key else (key, episode_info(path))
        self._infos = seen
        return sorted((info for _, info in seen.values()), key=lambda i: i.started, reverse=True)


def prune_episodes(runs_dir: Path, keep: int) -> int:
    """Delete the oldest episode files (by modification time) beyond the newest ``keep``; returns how many went."""
    if keep < 0:
        raise ValueError(f"keep must be >= 0 episodes, got {keep}")
    paths = []
    for path in Path(runs_dir).glob(f"*{EPISODE_SUFFIX}"):
        try:
            paths.append((path.lstat().st_mtime, path))
        except OSError:
            continue
    paths.sort(reverse=True)
    removed = 0
    for _, path in paths[keep:]:
        try:
            path.unlink()
            removed += 1
        except OSError as err:
            log.warning("could not remove old episode %s: %s", path, err)
    return removed


@dataclass(frozen=True)
class ReplayReport:
    solves: int
    """Solves replayed (all streams)."""
    max_twist_difference: float
    """Largest |twist component| difference between a recorded and a replayed solve."""
    max_covariance_difference: float
    joint_types_agree: bool
    replayed: list[ArticulationEstimate]
    """The replayed estimates of the "trial" stream, in order."""

    @property
    def reproduced(self) -> bool:
        """Every recorded estimate came back (to 1e-9)."""
        return self.joint_types_agree and self.max_twist_difference <= 1e-9 and self.max_covariance_difference <= 1e-9


def replay(episode: Episode | Path) -> ReplayReport:
    """Re-run the estimator on a recorded episode's measurements and compare its estimates with the recorded ones."""
    ep = episode if isinstance(episode, Episode) else read_episode(episode)
    journals: dict[str, EstimatorJournal] = {}
    solves, d_twist, d_cov, agree, replayed = 0, 0.0, 0.0, True, []
    for event in ep.events:
        kind, stream = event["event"], event.get("stream")
        if kind == "estimator":
            config = EstimatorConfig(**event["config"])
            journals[stream] = EstimatorJournal(np.array(event["T_world_base"]), config, stream=stream)
        elif kind in ("affordance", "force", "kinematic", "solve", "rollback"):
            if stream not in journals:
                raise ValueError(f"{ep.path}: a {kind} event of stream {stream!r} before its estimator event")
            journal = journals[stream]
            if kind == "rollback":
                journal.rollback(event["keep_kinematic"])
            elif kind != "solve":
                journal.add(kind, event)
            else:
                estimate = journal.solve()
                solves += 1
                d_twist = max(d_twist, float(np.abs(estimate.twist - np.array(event["twist"])).max()))
                d_cov = max(d_cov, float(np.abs(estimate.twist_covariance - np.array(event["covariance"])).max()))
                agree &= estimate.joint_type == event["joint_type"]
                if stream == "trial":
                    replayed.append(estimate)
    return ReplayReport(solves, d_twist, d_cov, agree, replayed)


@contextmanager
def export_path(episode_path: Path, out_path: Path, what: str) -> Iterator[Path]:
    """A temporary file beside ``out_path`` for an export of the episode at ``episode_path`` to write (``what``
    names the kind, for the error): renamed over ``out_path`` when the block ends, deleted if it raises, so nothing
    half-written is ever left at ``out_path``. ValueError when ``out_path`` is the episode itself."""
    episode_path, out_path = Path(episode_path), Path(out_path)
    if out_path.resolve() == episode_path.resolve():
        raise ValueError(f"{out_path}: the {what} file would overwrite the episode it is made from")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=out_path.parent, prefix=f".{out_path.name}.", suffix=".part")
    os.close(fd)
    try:
        yield Path(tmp_name)
        os.chmod(tmp_name, 0o644)
        os.replace(tmp_name, out_path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise


def _without_wall(value):
    """``value`` with every ``wall*`` key dropped (at any depth): what two runs of one trial must agree on."""
    if isinstance(value, dict):
        return {k: _without_wall(v) for k, v in value.items() if not k.startswith("wall")}
    if isinstance(value, list):
        return [_without_wall(v) for v in value]
    return value


def _first_difference(a, b, where: str) -> str | None:
    """Where the JSON values ``a`` and ``b`` first differ, and how; None where they are equal (floats bit for bit)."""
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return f"{where}: fields {sorted(a.keys() ^ b.keys())} are in one only"
        return next((d for k in a if (d := _first_difference(a[k], b[k], f"{where}.{k}")) is not None), None)
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{where}: {len(a)} against {len(b)} items"
        pairs = enumerate(zip(a, b, strict=True))
        return next((d for k, (x, y) in pairs if (d := _first_difference(x, y, f"{where}[{k}]"))), None)
    return None if a == b and type(a) is type(b) else f"{where}: {a!r} against {b!r}"


def episode_difference(a: Episode | Path, b: Episode | Path) -> str | None:
    """The first difference between two episodes, wall-clock times aside (``wall`` fields), as "event <k>
    (<kind>, t = <robot time> s).<field>: <value> against <value>"; None where they are the same to the last bit:
    the same trial (object, seed, prior, configuration) run in two processes must give None (docs/determinism.md)."""
    ea, eb = (e if isinstance(e, Episode) else read_episode(e) for e in (a, b))
    common = min(len(ea.events), len(eb.events))
    for k, (x, y) in enumerate(zip(ea.events[:common], eb.events[:common], strict=True)):
        found = _first_difference(_without_wall(x), _without_wall(y), "")
        if found is not None:
            return f"event {k} ({x.get('event')}, t = {x.get('t')} s){found}"
    if len(ea.events) != len(eb.events):
        return f"{len(ea.events)} events against {len(eb.events)}: the first {common} agree"
    return None


# ------------------------------------------------------------------------------------------------ the robot
class RecordingRobot(RobotDecorator):
    """Passes every call to ``robot`` and records what the controller measured and commanded: a ``sample`` event
    every ``sample_every`` control periods (the latest readings), and every grasp and release. Takes no extra
    sensor readings (a simulated sensor's noise draws stay as they were)."""

    def __init__(self, robot: RobotInterface, sink: Sink, sample_every: int = 8) -> None:
        if sample_every < 1:
            raise ValueError(f"sample_every must be >= 1, got {sample_every}")
        super().__init__(robot)
        self._sink, self.sample_every = sink, sample_every
        self._steps = 0
        self._q = self._q_cmd = self._wrench = self._p = self._R = None

    def command_joints(self, q_target: np.ndarray, qd_target: np.ndarray | None = None) -> None:
        self.robot.command_joints(q_target, qd_target)
        self._q_cmd = np.asarray(q_target, dtype=np.float64)

    def step(self) -> None:
        self.robot.step()
        self._steps += 1
        if self._steps % self.sample_every == 0:
            self._sink("sample", t=self.now(), q=self._q, q_cmd=self._q_cmd, wrench=self._wrench, p=self._p,
                       R_world_ee=self._R)  # fmt: skip

    def read_joints(self) -> np.ndarray:
        self._q = self.robot.read_joints()
        return self._q

    def read_T_world_ee(self) -> np.ndarray:
        T = self.robot.read_T_world_ee()
        self._p, self._R = T[:3, 3].copy(), T[:3, :3].copy()
        return T

    def read_wrench(self) -> np.ndarray:
        self._wrench = self.robot.read_wrench()
        return self._wrench

    def close_gripper(self) -> bool:
        held = self.robot.close_gripper()
        self._sink("gripper", t=self.now(), closed=True, held=bool(held))
        return held

    def open_gripper(self) -> None:
        self.robot.open_gripper()
        self._sink("gripper", t=self.now(), closed=False)

    def now(self) -> float:
        """[s] robot time since the wrapper was made (the trial's start): the episode's ``t``."""
        return self._steps * self.robot.dt
