"""The simulated robot cell: one world, its command queue, real-time pacing, and the trials run in it -- what the
operator app, its headless scripted clicks and the kiosk drive.

All of SAPIEN's physics and the closed-loop controller live on the cell's own thread, paced to real time. Other
threads (viser's callbacks, the kiosk, a test) talk to it through methods that queue a command and return a
:class:`concurrent.futures.Future`: :meth:`Cell.click`, :meth:`Cell.reset`; :meth:`Cell.stop` and :meth:`Cell.close`
reach a running trial's controller at once. What happens in the cell it emits as typed events (:data:`CellEvent`:
:class:`SceneLoaded`, :class:`Snapshot`, :class:`~sim.trial.ClickAccepted`, :class:`EstimateUpdated`,
:class:`StateChanged`, :class:`TrialEnded`, :class:`Message`) into the sinks that subscribed
(:meth:`Cell.subscribe`), called on the cell's thread -- a sink must return quickly (hand the event to another
thread). A failing sink is logged and never stops the simulation. Nothing here knows who subscribed.

A click goes: camera frame -> click segmentation (pipeline.perception.click) -> visual prior and grasp point -> the
controller's trial (pipeline.control.controller) -> outcome scored against the simulator's ground truth -> the arm parks
again where the camera sees the whole object. A click while a trial runs is refused (the Future raises BusyError).
"""

from __future__ import annotations

import enum
import gc
import logging
import math
import queue
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from pipeline.control.controller import ControllerConfig, Failure, OpeningController, StepRecord, TrialState
from pipeline.control.motion import ArmKinematics
from pipeline.control.stance import base_move_duration
from pipeline.perception.click import ClickConfig
from pipeline.perception.segment import SegmentationError
from pipeline.recording.camera import camera_fields, depth_fields
from pipeline.recording.episode import DiskSpaceError, prune_episodes
from pipeline.robot_interface import RGBDFrame, RobotDecorator, RobotInterface
from sim import articulated, native_memory, objects
from sim.articulated import ArticulatedModel
from sim.perception import Perception
from sim.segmentation import click_pixel
from sim.trial import (
    CAMERA_RECORD,
    BaseKind,
    ClickAccepted,
    EpisodeStart,
    TrialOutcome,
    TrialRunner,
    build_world,
    check_base_kind,
    visible_click,
)
from sim.world import TOOL_OFFSET, World, WorldConfig, restore

log = logging.getLogger("ajar.cell")

CABINET = objects.CABINET
DOOR_NAMES = ("top left, hinged left", "top right, hinged right", "bottom left, drawer", "bottom right, sliding")


class BusyError(RuntimeError):
    """A command the cell cannot take now (a trial is running); the message says what to do."""


class StoppedError(RuntimeError):
    """The command was cancelled or cut short by Stop (the arm holds where it was)."""


class CellState(enum.StrEnum):
    """What the cell does when no trial runs (a running trial's state is its controller's TrialState)."""

    IDLE = "idle"
    STOPPED = "stopped"
    """After a Stop, until the next command."""
    LOADING = "loading"
    PARKING = "parking"
    SEGMENTING = "segmenting"


MODEL = "model"
"""SceneChoice.object of an outside model file (SceneChoice.path)."""


@dataclass(frozen=True)
class SceneChoice:
    """Which object stands in front of the robot."""

    object: str = CABINET
    """'cabinet' (the ambiguous cabinet: four doors that look alike), a procedural family (sim.objects.FAMILIES), or
    'model': the URDF or MJCF file ``path``."""
    seed: int = 0
    """Draws the procedural object (and the sensor noise)."""
    door: int = 0
    """The part a scripted click targets and the robot stands in front of: the cabinet's door 0..3 (DOOR_NAMES), a
    model's part (its movable joints in file order); procedural objects have part 0."""
    path: Path | None = None
    """The model file (object 'model'): .urdf, or .xml / .mjcf (MJCF)."""
    part_name: str = ""
    """The model's part ``door``, by its joint's name (for the label)."""

    def label(self) -> str:
        if self.object == CABINET:
            return f"cabinet, door {self.door} ({DOOR_NAMES[self.door]})"
        if self.object == MODEL:
            return f"{self.path.name if self.path else '?'}: {self.part_name or f'part {self.door}'}"
        return f"{self.object} (seed {self.seed})"

    def check(self) -> None:
        """ValueError saying what is wrong with the choice."""
        if self.object == MODEL:
            if self.path is None or not Path(self.path).is_file():
                raise ValueError(f"no model file {self.path}")
        else:
            objects.check_scene_object(self.object, self.door)


def model_choices(path: Path) -> list[SceneChoice]:
    """One SceneChoice per movable part of a model file (ModelError when the file is not a usable model)."""
    model = articulated.load_model(Path(path))
    return [SceneChoice(MODEL, 0, i, Path(path), part.name) for i, part in enumerate(model.parts)]


RUNS_KEEP = 200
"""Episodes the app keeps by default (the oldest are deleted after each trial): with the camera, 3-10 MB each (16
MB per minute of robot time), about 1-2 GB, where an unbounded folder filled the disk over a long demo."""


@dataclass(frozen=True)
class CellConfig:
    """The cell and how trials run in it."""

    scene: SceneChoice = SceneChoice()
    stream_fps: float = 15.0
    """[Hz] camera frames published per second of robot time (paced to real time)."""
    stream_scale: float = 0.75
    """The published frames are rendered at this fraction of the camera's resolution (0.75 costs a third less than
    the full 640 x 480, which this 2-core machine cannot stream at 25 fps in real time: bench.app); clicks are made
    in the full-resolution frame, in its pixels."""
    depth_period: float = 1.0
    """[s] a stream frame carries depth (for the point cloud) this often; the others are colour only (cheaper)."""
    real_time: bool = True
    """Pace the simulation to the wall clock (False: trials as fast as they go -- tests, benchmarks; an idle
    cell, holding the arm, still streams at about real time rather than spin a core)."""
    park_time: float = 1.5
    """[s] the arm returns to its parked posture (out of the camera's view of the object) over this long."""
    encoder_noise: float = 2e-4
    """[rad] std of the joint encoders."""
    wrench_noise: float = 0.3
    """[N] std of each wrist force component."""
    click: ClickConfig = ClickConfig()
    controller: ControllerConfig = ControllerConfig()
    base: BaseKind = "mobile"
    """The robot (sim.trial.TrialConfig.base): "fixed", the iiwa on a pedestal stood where it reaches the part, or
    "mobile", the iiwa on its mobile base, parking from the vision's estimate and moving with the arm."""
    runs_dir: Path | None = Path("runs")
    """Every trial is recorded here as an episode (pipeline.recording.episode); None: not recorded."""
    episode_camera: bool = True
    """A trial's episode keeps the stream's frames as it shows them (pipeline.recording.camera: JPEG at
    ``stream_fps``, depth every ``depth_period``; about 16 MB per minute of robot time)."""
    runs_keep: int | None = RUNS_KEEP
    """Keep at most this many episodes under ``runs_dir`` (the oldest are deleted after each trial; an episode is
    3-10 MB with the camera); None: all."""
    watchdog: float = 10.0
    """[s] the cell's thread silent this long (no physics step, no command finished) is reported; when paced
    to the wall clock (``real_time``) a running trial is also told to stop (it does at its next step). Unpaced
    (headless runs, tests, benchmarks), the simulation waits for the thread: a silence there is a slow machine, not
    an arm moving unwatched -- in CI a headless trial was stopped this way 10 s into its approach."""

    def __post_init__(self) -> None:
        check_base_kind(self.base, "CellConfig.base")
        checks = {"stream_fps": self.stream_fps > 0, "stream_scale": 0 < self.stream_scale <= 1,
                  "depth_period": self.depth_period > 0, "park_time": self.park_time > 0,
                  "encoder_noise": self.encoder_noise >= 0, "wrench_noise": self.wrench_noise >= 0,
                  "watchdog": self.watchdog > 0,
                  "runs_keep": self.runs_keep is None or self.runs_keep >= 1}  # fmt: skip
        for name, ok in checks.items():
            value = getattr(self, name)
            if not (ok and (value is None or math.isfinite(value))):
                raise ValueError(f"CellConfig.{name} = {value} is out of range (see its docstring)")


@dataclass(frozen=True)
class Snapshot:
    """What the cell looks like at one instant (published at stream_fps)."""

    time: float
    """[s] robot time since the scene was loaded."""
    rgb: np.ndarray
    """(h, w, 3) uint8 the camera's colour image at ``scale`` of the click frame's size: the video stream."""
    frame: RGBDFrame | None
    """The stream's full RGB-D frame (depth, intrinsics, pose) every ``depth_period`` [s], else None."""
    scale: float
    """Stream frame size over the click frame's: a stream pixel (u, v) is the click pixel (u, v) * scale."""
    q: np.ndarray
    """(dof,) [rad, m] the robot's joint positions (the arm's 7; a mobile base's x, y, yaw and lift first)."""
    part_q: np.ndarray
    """(n_parts,) [rad or m] the object's joint positions."""
    T_world_object: np.ndarray
    """(4, 4) the object's frame O."""
    wrench: np.ndarray
    """(6,) wrist force [N] and torque [N m], world frame."""
    state: CellState | TrialState
    """The running trial's state, else the cell's."""


@dataclass(frozen=True)
class SceneLoaded:
    """A scene was (re)loaded: the object closed, the arm parked."""

    scene: SceneChoice
    model: ArticulatedModel
    world_config: WorldConfig


@dataclass(frozen=True)
class EstimateUpdated:
    """The estimator re-solved (the vision-only preview included)."""

    record: StepRecord


@dataclass(frozen=True)
class StateChanged:
    """The cell's state, or its running trial's, changed."""

    state: CellState | TrialState


@dataclass(frozen=True)
class TrialEnded:
    """A trial ended, scored against the simulator's ground truth."""

    outcome: TrialOutcome


@dataclass(frozen=True)
class Message:
    """Something the operator should read."""

    text: str
    error: bool = False


CellEvent = SceneLoaded | Snapshot | ClickAccepted | EstimateUpdated | StateChanged | TrialEnded | Message
"""Everything the cell emits, in the order it happens, on the cell's thread."""
Sink = Callable[[CellEvent], None]
"""Where the cell's events go (:meth:`Cell.subscribe`): it must return quickly."""


_BUSY = "a trial is running: Stop it (or wait for it to end) before clicking again"


def _failed(err: Exception) -> Future:
    """A Future already holding ``err``: a command refused before it reaches the cell's thread."""
    future: Future = Future()
    future.set_exception(err)
    return future


@dataclass
class _Command:
    kind: str
    args: tuple = ()
    future: Future = field(default_factory=Future)
    queued_at: float = field(default_factory=time.monotonic)


PLACEMENTS_KEPT = 64
"""Scenes whose searched stance a cell keeps (the least recently used go first): each scene picked again parks the
robot where it did, and a client picking seed after seed does not grow the cell without bound."""


class _Recent:
    """A mapping that keeps its ``size`` most recently used entries."""

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError(f"_Recent needs a size >= 1, got {size}")
        self.size, self._items = size, OrderedDict()

    def get(self, key, default=None):
        if key not in self._items:
            return default
        self._items.move_to_end(key)
        return self._items[key]

    def put(self, key, value) -> None:
        self._items[key] = value
        self._items.move_to_end(key)
        while len(self._items) > self.size:
            self._items.popitem(last=False)

    def __len__(self) -> int:
        return len(self._items)


class _Commands:
    """The cell's command queue: at most one reset and one click wait at a time (a newer reset replaces the waiting
    one's scene); Stop cancels whatever waits."""

    def __init__(self) -> None:
        self._queue: queue.Queue[_Command] = queue.Queue()
        self._lock = threading.Lock()
        self._pending: dict[str, _Command] = {}  # "reset", "click": the one queued command of that kind not started
        self.open = True

    def put(self, kind: str, args: tuple, pending: str | None = None) -> Future:
        """Queue a command; ``pending`` names its kind among those that wait one at a time: a second click while
        one waits is refused (BusyError), a second reset takes the waiting one's place (the same Future)."""
        with self._lock:
            if not self.open:
                raise RuntimeError("the cell has shut down")
            waiting = self._pending.get(pending) if pending is not None else None
            if waiting is not None and pending == "click":
                return _failed(BusyError("a click is already waiting to be segmented; wait for it"))
            if waiting is not None:
                waiting.args = args
                return waiting.future
            command = _Command(kind, args)
            if pending is not None:
                self._pending[pending] = command
            self._queue.put(command)
            return command.future

    def take(self) -> _Command | None:
        """The next command (it no longer holds its kind's waiting place), or None."""
        try:
            command = self._queue.get_nowait()
        except queue.Empty:
            return None
        with self._lock:
            for key, pending in list(self._pending.items()):
                if pending is command:
                    del self._pending[key]
        return command

    def cancel_all(self) -> int:
        """Cancel every waiting command (their Futures raise StoppedError); returns how many."""
        cancelled = 0
        while (command := self.take()) is not None:
            cancelled += 1
            if not command.future.done():
                command.future.set_exception(StoppedError(f"{command.kind} cancelled by Stop"))
        return cancelled

    def empty(self) -> bool:
        return self._queue.empty()

    def qsize(self) -> int:
        """Commands waiting (approximately, as queue.Queue's)."""
        return self._queue.qsize()


class Cell:
    """The cell's thread and its commands (see the module docstring). Use as a context manager or call
    :meth:`shutdown`. ``sinks`` receive every event from the first scene on (:meth:`subscribe` adds more)."""

    def __init__(self, config: CellConfig | None = None, sinks: list[Sink] = ()) -> None:
        self.config = config if config is not None else CellConfig()
        native_memory.limit_arenas()  # before the cell's threads start: a world a trial, for hours (sim.native_memory)
        self.sinks: list[Sink] = list(sinks)
        self.kinematics = ArmKinematics(tool_offset=TOOL_OFFSET)
        """The robot's kinematics (the loaded world's: a mobile robot's root sits on the scene's floor)."""
        self._commands = _Commands()
        self._controller: OpeningController | None = None
        self._runner: TrialRunner | None = None
        """The running trial's (its episode gets the stream's frames)."""
        self._state = CellState.IDLE
        self._placements = _Recent(PLACEMENTS_KEPT)
        self._running = True
        self.scene = self.config.scene
        self.world: World | None = None
        self.stance = None
        """Where the loaded scene stood the robot and the object (sim.placement.Placement), or None (the default
        layout)."""
        self.robot: _StreamingRobot | None = None  # the world, streaming and pacing after every step
        self._stream: _Stream | None = None
        self.last_outcome: TrialOutcome | None = None
        self._trials = 0
        self._trial_ended_at = -math.inf
        self._errors, self._last_error = 0, None  # commands that raised (a trial that crashed ends run_click)
        self._stopped_at = -math.inf  # wall time of the last Stop: commands queued before it are cancelled
        self._halted = False  # a Stop holds the arm until the next command queued after it
        self._heartbeat = _Heartbeat()  # the cell's thread's: each physics step and command
        controller = self.config.controller
        self._grip = GripWatch(controller.force_trip * controller.max_force, controller.max_dropped_time)
        """The idle loop's watch on a hand left holding a part (after a Stop or a watchdog stop)."""
        self.stalls = 0
        """Times the watchdog found the cell's thread silent for CellConfig.watchdog seconds."""
        self._thread = threading.Thread(target=self._main, name="ajar-cell", daemon=True)
        self._thread.start()
        self._watchdog = threading.Thread(target=_watch, args=(self,), name="ajar-cell-watchdog", daemon=True)
        self._watchdog.start()
        self.warmed_up = threading.Event()
        """Set once the perception services are loaded and run once (the flow network's first call costs ~1.5 s
        of torch set-up, which the operator's first click would otherwise wait for)."""
        self.perception = Perception(self.config.click)
        """The click's perception services (sim.perception), loaded once and shared by every trial in the cell."""

        def warm_up() -> None:
            self.perception.warm_up()
            self.warmed_up.set()

        threading.Thread(target=warm_up, name="ajar-warm-up", daemon=True).start()
        self.reset(self.config.scene)

    def subscribe(self, sink: Sink) -> None:
        """Send the cell's events to ``sink`` from now on (called on the cell's thread: return quickly)."""
        self.sinks.append(sink)

    # ------------------------------------------------------------------------------------------------ commands
    def click(self, u: float, v: float, trial_config: ControllerConfig | None = None) -> Future:
        """Queue a click at pixel (u, v) of the camera image. The Future gives ClickAccepted once the trial starts,
        or raises SegmentationError (the click selects no part) or BusyError (a trial is running)."""
        try:
            u, v = float(u), float(v)
        except (TypeError, ValueError):
            return _failed(SegmentationError(f"the click ({u!r}, {v!r}) is not a pixel"))
        if not (math.isfinite(u) and math.isfinite(v)):
            return _failed(SegmentationError(f"the click ({u}, {v}) is not a finite pixel"))
        if self._controller is not None:
            return _failed(BusyError(_BUSY))
        return self._commands.put("click", (u, v, trial_config), pending="click")

    def click_handle(self, index: int | None = None, trial_config: ControllerConfig | None = None) -> Future:
        """A scripted click on the handle of part ``index`` (default: the scene's door) where the camera sees it
        now; then exactly the path of :meth:`click`."""
        if self._controller is not None:
            return _failed(BusyError(_BUSY))
        return self._commands.put("click_handle", (index, trial_config), pending="click")

    def reset(self, scene: SceneChoice | None = None) -> Future:
        """Load ``scene`` (default: the current one) afresh: the object closed, the arm parked. A running trial is
        stopped first. The Future gives the SceneChoice once loaded (ValueError for an unknown object)."""
        scene = scene if scene is not None else self.scene
        try:
            scene.check()
        except ValueError as err:
            return _failed(err)
        controller = self._controller
        if controller is not None:
            controller.request_stop()  # the trial ends; the reset queued after it runs next
        return self._commands.put("reset", (scene,), pending="reset")

    def stop(self) -> bool:
        """Halt whatever the cell does, at once: a running trial (its controller stops the arm and holds), the
        segmentation of a click (its trial does not start), the park (the arm holds where it is), and every command
        still queued (their Futures raise StoppedError). The arm holds until a command queued after this one.
        Returns whether anything was running or queued."""
        self._stopped_at = time.monotonic()
        self._halted = True
        robot = self.robot
        if robot is not None:  # the hold at once, between two physics steps; the controller ends the trial after
            robot.halt_now()
        controller = self._controller  # read once: the cell's thread may clear it meanwhile
        if controller is not None:
            controller.request_stop()
        cancelled = self._commands.cancel_all()
        return controller is not None or cancelled > 0 or self._state is not CellState.IDLE

    def close(self) -> bool:
        """End the opening where it is (or the hold) and close the part. Returns whether a trial was running."""
        controller = self._controller
        if controller is None:
            return False
        controller.request_close()
        return True

    @property
    def state(self) -> CellState | TrialState:
        """The running trial's state, else the cell's (STOPPED after a Stop, until the next command)."""
        controller = self._controller
        if controller is not None:
            return controller.state
        return CellState.STOPPED if self._halted and self._state is CellState.IDLE else self._state

    @property
    def busy(self) -> bool:
        return self._controller is not None or self._state is not CellState.IDLE

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until no trial runs and nothing is queued; returns False on timeout."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.busy or not self._commands.empty():
            if deadline is not None and time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    def run_click(self, u: float | None = None, v: float | None = None, handle: int | None = None,
                  timeout: float = 300.0) -> TrialOutcome:  # fmt: skip
        """Click (pixel, or the handle of part ``handle``) and wait for the trial to end: the headless path.
        Raises what the click raises; TimeoutError if the trial outlasts ``timeout`` [s] of wall time."""
        self.wait_idle(timeout)
        before, errors = self._trials, self._errors
        future = self.click(u, v) if handle is None else self.click_handle(handle)
        future.result(timeout=timeout)
        deadline = time.monotonic() + timeout
        while self._trials == before or self.busy:
            if self._errors > errors:
                raise RuntimeError(f"the trial crashed: {self._last_error!r} (see the log)")
            if time.monotonic() > deadline:
                raise TimeoutError(f"the trial did not end within {timeout} s")
            time.sleep(0.02)
        return self.last_outcome

    def shutdown(self) -> None:
        self.stop()
        self._commands.open = False
        self._running = False
        self._thread.join(timeout=10)

    def __enter__(self) -> Cell:
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()

    # ------------------------------------------------------------------------------------------------ the thread
    def _set_state(self, state: CellState) -> None:
        """The cell's own state (a running trial's states come from its controller), emitted when it changes."""
        if state is not self._state:
            self._state = state
            self._publish(StateChanged(state))

    def _main(self) -> None:
        while self._running:
            self._heartbeat.beat()
            command = self._commands.take()
            if command is not None:
                self._execute(command)
                continue
            if self.world is None:
                time.sleep(0.01)
                continue
            # idle: hold the arm, keep the stream going, and watch a hand a Stop left on a handle
            try:
                for _ in range(max(1, int(round(1 / (self.config.stream_fps * self.world.dt))))):
                    self.robot.step()
                    if self._grip.watch(self.world):
                        self._publish(Message(self._grip.last, True))
            except Exception:  # noqa: BLE001 -- keep serving; a broken world is replaced by the next Reset
                log.exception("the idle simulation step failed")
                time.sleep(1.0)
            if not self.config.real_time:  # unpaced: nothing waits on an idle world, so give the CPU back
                time.sleep(1.0 / self.config.stream_fps)

    def _execute(self, command: _Command) -> None:
        if command.queued_at <= self._stopped_at:  # queued before a Stop that missed it in the queue
            if not command.future.done():
                command.future.set_exception(StoppedError(f"{command.kind} cancelled by Stop"))
            return
        self._halted = False  # a command after the Stop: the cell moves again
        if self.robot is not None:
            self.robot.release()
        try:
            if command.kind == "reset":
                command.future.set_result(self._load(*command.args))
            elif command.kind in ("click", "click_handle"):
                self._run_click(command)
            else:
                raise ValueError(f"unknown command {command.kind!r}")
        except Exception as err:  # noqa: BLE001 -- the cell keeps serving; the caller gets the error
            self._errors += 1
            self._last_error = err
            if not command.future.done():
                command.future.set_exception(err)
            if not isinstance(err, (SegmentationError, BusyError, StoppedError, DiskSpaceError)):
                log.exception("command %s failed", command.kind)
            self._publish(Message(f"{command.kind}: {err}", True))
        finally:
            self._set_state(CellState.IDLE)

    def _load(self, scene: SceneChoice) -> SceneChoice:
        self._set_state(CellState.LOADING)
        c = self.config
        if _reusable(self, scene):  # the same world again: put it back as built (sim.world.restore)
            model, key = self.world.model, None
            self.world, stance = restore(self.world), self.stance
        else:
            if scene.object == CABINET:  # the world's default layout: the camera sees every door
                model, part, key = objects.model(objects.ambiguous_cabinet()), scene.door, None
            elif scene.object == MODEL:
                model, part, key = articulated.load_model(scene.path), scene.door, (str(scene.path), scene.door)
                if not 0 <= part < len(model.parts):
                    raise ValueError(f"{scene.path} has parts 0..{len(model.parts) - 1}, not {part}")
            else:
                model, part, key = objects.model(objects.random_object(scene.seed, scene.object)), 0, scene
            # the stance an operator would park a mobile base at (sim.placement), searched for once per scene
            self.world, stance = build_world(model, part, scene.seed, encoder_noise=c.encoder_noise,
                                             wrench_noise=c.wrench_noise, place=key is not None,
                                             stance=self._placements.get(key), base=c.base)  # fmt: skip
        self.kinematics = self.world.kinematics
        if key is not None:
            self._placements.put(key, stance)
        self.stance = stance
        world_config = self.world.config
        self._stream = _Stream(self.world, self.config, lambda snapshot: _stream_out(self, snapshot),
                               lambda: self.state, self._heartbeat.beat)  # fmt: skip
        self.robot = _StreamingRobot(self.world, self._stream.after_step)
        # the old world's SAPIEN scene and render buffers sit in reference cycles: free them now (else they wait
        # for a full collection; a kiosk soak grew 960 -> 1550 MB in 12 trials, flat at 1065 MB with this), and
        # hand the freed pages back to the system (sim.native_memory: glibc keeps them, fragmented, otherwise)
        gc.collect()
        native_memory.give_back()
        self.scene = scene
        self._rng = np.random.default_rng(scene.seed)
        self._publish(SceneLoaded(scene, model, world_config))
        self._publish(Message(f"loaded {scene.label()}"))
        self._stream.publish_now()
        return scene

    def _run_click(self, command: _Command) -> None:
        world = self.world
        if command.queued_at < self._trial_ended_at:  # queued while a trial ran: it meant what was on screen then
            raise BusyError("the click arrived while a trial was running; click again")
        if command.kind == "click_handle":
            index, trial_config = command.args
            index = self.scene.door if index is None else index
            if not 0 <= index < len(world.model.parts):
                raise ValueError(f"{world.model.name} has parts 0..{len(world.model.parts) - 1}, not {index}")
        else:
            u, v, trial_config = command.args
        started = time.monotonic()
        if world.grasping or np.abs(world.read_joints() - world.q_ready).max() > 0.05:
            self._set_state(CellState.PARKING)  # a stopped trial left the arm where it was: free the view first
            _park(self, world)
            if self._halted:
                raise StoppedError("Stop pressed during the park: the click was dropped")
        self._set_state(CellState.SEGMENTING)
        frame = world.read_camera()
        if command.kind == "click_handle":
            u, v = click_pixel(frame, visible_click(world, frame, index, self._rng))
        runner = TrialRunner(world, robot=self.robot, runs_dir=self.config.runs_dir, perception=self.perception,
                             observer=lambda record: self._publish(EstimateUpdated(record)),
                             on_state=lambda state: self._publish(StateChanged(state)), camera=None)  # fmt: skip
        self._runner = runner  # its episode, while it records, gets the stream's frames (_stream_out)
        accepted = runner.accept(frame, (u, v), self._rng, seed=self.scene.seed)
        self._heartbeat.beat()  # the segmentation and the prior took their time: the thread is alive
        if self._halted:
            raise StoppedError("Stop pressed while the click was segmented: no trial started")
        config = trial_config if trial_config is not None else self.config.controller

        def on_start(controller: OpeningController) -> None:
            self._heartbeat.beat()  # the watchdog measures a trial's silence from its start
            self._controller = controller
            if self._halted:  # Stop came between the segmentation and the controller
                controller.request_stop()
            command.future.set_result(accepted)
            self._publish(accepted)

        index = accepted.part_index
        start = EpisodeStart(world.model.name, None if index is None else world.model.parts[index].name, index,
                             self.scene.seed, (u, v), accepted.clicked.grasp_world, accepted.T_world_grasp, config,
                             self.config.click, self.perception.segmenter, scene=self.scene,
                             stance=self.stance)  # fmt: skip
        try:
            outcome = runner.run(accepted, config, self.scene.seed, start, part_index=accepted.part_index,
                                 on_start=on_start)  # fmt: skip
        finally:
            self._controller = self._runner = None
            self._trial_ended_at = time.monotonic()
        outcome = replace(outcome, wall_s=time.monotonic() - started)
        self.last_outcome = outcome
        self._trials += 1
        if self.config.runs_keep is not None and self.config.runs_dir is not None:
            prune_episodes(self.config.runs_dir, self.config.runs_keep)
        self._publish(TrialEnded(outcome))
        self._publish(Message(outcome.describe(), not outcome.success))
        result = outcome.result
        if result.failure is not Failure.STOPPED and not self._halted:
            self._set_state(CellState.PARKING)
            _park(self, self.world)

    def _publish(self, event: CellEvent) -> None:
        for sink in list(self.sinks):
            try:
                sink(event)
            except Exception:  # noqa: BLE001 -- a broken view must not stop the robot
                log.exception("sink %r failed on %s", sink, type(event).__name__)


def _stream_out(cell: Cell, snapshot: Snapshot) -> None:
    """A stream frame: into the cell's running trial's episode (CellConfig.episode_camera), then to its sinks. Its
    ``t`` is the robot time it shows: the stream runs a frame behind the physics."""
    runner = cell._runner
    episode = runner.episode if runner is not None and cell.config.episode_camera else None
    if episode is not None and episode.clock is not None:
        t = episode.clock() - (cell.world.time - snapshot.time)
        if t < 0:  # staged before the trial started
            cell._publish(snapshot)
            return
        try:
            episode.write("camera", t=t, **camera_fields(snapshot.rgb, CAMERA_RECORD.jpeg_quality))
            if snapshot.frame is not None:
                f = snapshot.frame
                episode.write("depth", t=t, **depth_fields(f.depth, f.intrinsics, f.T_world_camera))
        except (OSError, ValueError) as err:  # a full disk: the trial goes on, its record without the camera
            log.warning("the camera frame at t = %.2f s was not recorded: %s", t, err)
    cell._publish(snapshot)


def _reusable(cell: Cell, scene: SceneChoice) -> bool:
    """``cell``'s loaded world is the one ``scene`` would build: the ambiguous cabinet (its layout is the world's
    default, whichever door) with the same seed. A procedural or outside object stands where its part's stance puts
    it, so it is built afresh."""
    loaded = cell.scene if cell.world is not None else None
    return loaded is not None and loaded.object == CABINET == scene.object and loaded.seed == scene.seed


def _park(cell: Cell, world: World) -> None:
    """Park ``cell``'s robot (park_arm) in ``world``; a park that ended early, not by a Stop, says why."""
    controller = cell.config.controller
    ended = park_arm(cell.robot, cell.config.park_time, lambda: cell._halted, world.q_ready, world.kinematics,
                     trip_force=controller.force_trip * controller.max_force)  # fmt: skip
    if ended is not None and not cell._halted:
        log.warning("the park ended early: %s", ended)
        cell._publish(Message(f"the park ended early: {ended}", True))


def _watch(cell: Cell) -> None:
    """The cell's watchdog (its own thread): report a cell thread that has gone silent; paced to the wall clock, tell
    a running trial to stop."""
    reported = False
    while cell._running:
        time.sleep(min(0.5, cell.config.watchdog / 4))
        silent = cell._heartbeat.silent()
        if silent < cell.config.watchdog:
            reported = False
            continue
        if not reported:
            reported = True
            cell.stalls += 1
            log.error("the cell's thread has been silent for %.1f s (state %s)", silent, cell.state)
            stopping = ": stopping" if cell.config.real_time and cell._controller is not None else ""
            cell._publish(Message(f"the robot's thread is not responding ({silent:.0f} s){stopping}", True))
        controller = cell._controller
        if controller is not None and cell.config.real_time:
            controller.request_stop()


class _Stream:
    """After every physics step, on the cell's thread: the camera stream and real-time pacing.

    A frame is staged at ``stream_fps`` of robot time -- the joints, the wrench and the state read then, the picture
    handed to the renderer's own threads (sim.camera) -- and published as a :class:`Snapshot` when the next one is
    staged, by then rendered: the physics and the controller step on while it renders, and the stream runs one
    frame behind. Paced to the wall clock, the thread sleeps off what robot time is ahead of it."""

    def __init__(self, world: World, config: CellConfig, publish: Sink, state: Callable[[], object],
                 beat: Callable[[], None]) -> None:  # fmt: skip
        self.world, self.config, self._publish, self._state_of, self._beat = world, config, publish, state, beat
        self._staged: tuple[Snapshot, tuple, bool] | None = None  # (the snapshot without its picture, the ticket,
        # with depth)
        self._last_frame_time = self._last_depth_time = -1.0
        self._sim_start, self._wall_start = world.time, time.monotonic()

    def after_step(self) -> None:
        self._beat()
        world = self.world
        if world.time - self._last_frame_time < 1.0 / self.config.stream_fps - 1e-9:
            return
        self._last_frame_time = world.time
        self._collect()
        self._stage()
        if self.config.real_time:
            ahead = (world.time - self._sim_start) - (time.monotonic() - self._wall_start)
            if ahead > 0:
                time.sleep(ahead)
            elif ahead < -0.5:  # fell behind (a slow render, a long solve): do not rush to catch up
                self._sim_start, self._wall_start = world.time, time.monotonic()

    def publish_now(self) -> None:
        """Stage a frame and publish it at once (a scene just loaded: the operator sees it without waiting)."""
        self._stage()
        self._collect()

    def _stage(self) -> None:
        world, c = self.world, self.config
        depth = world.time - self._last_depth_time >= c.depth_period - 1e-9 or self._last_depth_time < 0
        if depth:
            self._last_depth_time = world.time
        ticket = world.camera.stage(c.stream_scale)
        snapshot = Snapshot(time=world.time, rgb=np.zeros((0, 0, 3), np.uint8), frame=None, scale=c.stream_scale,
                            q=world.read_joints(), part_q=world.part_joint_positions(),
                            T_world_object=world.config.T_world_object, wrench=world.read_wrench(),
                            state=self._state_of())  # fmt: skip
        self._staged = (snapshot, ticket, depth)

    def _collect(self) -> None:
        if self._staged is None:
            return
        (snapshot, ticket, depth), self._staged = self._staged, None
        picture = self.world.camera.collect(ticket, depth)
        if picture is None:  # the camera took another picture meanwhile (a click's frame): this one is gone
            return
        frame = picture if depth else None
        self._publish(replace(snapshot, rgb=frame.rgb if depth else picture, frame=frame))


class _StreamingRobot(RobotDecorator):
    """The world, calling ``after_step`` (the cell's stream and pacing) after every physics step; and the Stop's
    latch: :meth:`halt_now`, from any thread, holds the robot where it is between two physics steps, and until
    :meth:`release` every joint command is dropped -- the hold stands whatever the controller, busy in a solve when
    the Stop came, sends before it reads the Stop. A Stop no longer waits for the cell's thread to come round to it
    (under a flood of messages that took up to a second)."""

    def __init__(self, world: World, after_step) -> None:
        super().__init__(world)
        self._after_step = after_step
        self._lock = threading.Lock()  # one physics step or one command at a time
        self.latched = False
        """A Stop holds the robot: commands are dropped."""

    def command_joints(self, q_target: np.ndarray, qd_target: np.ndarray | None = None) -> None:
        with self._lock:
            if not self.latched:
                super().command_joints(q_target, qd_target)

    def step(self) -> None:
        with self._lock:
            super().step()
        self._after_step()

    def halt_now(self) -> None:
        """Hold the robot where it is now, and drop every command until :meth:`release` (any thread)."""
        world = self.robot
        with self._lock:
            self.latched = True  # every joint stays where it truly is, still (the encoders' noise and dropouts aside)
            world.command_joints(np.asarray(world.robot.get_qpos(), dtype=np.float64))

    def release(self) -> None:
        """Take commands again (a command queued after the Stop runs)."""
        with self._lock:
            self.latched = False


class _Heartbeat:
    """When the cell's thread last showed it is alive (the watchdog reads it from its own thread)."""

    def __init__(self) -> None:
        self._at = time.monotonic()

    def beat(self) -> None:
        self._at = time.monotonic()

    def silent(self) -> float:
        """[s] since the last beat."""
        return time.monotonic() - self._at


def park_arm(robot: RobotInterface, duration: float, halted: Callable[[], bool], q_park: np.ndarray,
             kinematics: ArmKinematics | None = None, trip_force: float = math.inf,
             timeout: float | None = None) -> str | None:  # fmt: skip
    """Let go and bring the robot back to its parked posture ``q_park`` (dof,) (the arm's Q_READY; a mobile base at
    home) over ``duration`` [s] -- longer if a mobile base (``kinematics``) needs longer within its limits -- in joint
    space (the sim ignores arm-object contact), then let it settle. It ends where the robot is, holding there, on a
    Stop (``halted()``), when the wrist force reaches ``trip_force`` [N] (the arm met something), or after
    ``timeout`` [s] of robot time (default: twice the motion's duration and the settling). Returns None when the
    robot parked, else why it did not."""
    robot.open_gripper()
    q_start = robot.read_joints()
    if kinematics is not None and kinematics.base_dof:  # a cosine profile's peak speed and acceleration are within
        duration = max(duration, 0.93 * base_move_duration(kinematics, q_start, q_park))  # a minimum-jerk's 0.93 T
    n, settle = max(1, int(round(duration / robot.dt))), int(round(0.3 / robot.dt))
    limit = int(round((timeout if timeout is not None else 2 * (duration + 0.3)) / robot.dt))
    for i in range(1, n + settle + 1):
        if halted():
            ended = "Stop pressed"
        elif i > limit:
            ended = f"it took longer than {limit * robot.dt:.1f} s"
        elif not float(np.linalg.norm(robot.read_wrench()[:3])) < trip_force:
            ended = f"the wrist force reached {trip_force:.0f} N"
        else:
            if i <= n:
                a = 0.5 - 0.5 * math.cos(math.pi * i / n)
                robot.command_joints(q_start + a * (q_park - q_start))
            robot.step()
            continue
        robot.command_joints(robot.read_joints())
        return ended
    return None


class GripWatch:
    """A hand left holding a part while no trial runs -- after a Stop, or the watchdog's stop, the arm halts with its
    grasp -- is watched from the idle loop: above ``trip_force`` [N] (a spring-loaded door pulling against it), or
    with the wrist force unread for ``max_dropped`` [s], the fingers open."""

    def __init__(self, trip_force: float, max_dropped: float) -> None:
        self.trip_force, self.max_dropped = trip_force, max_dropped
        self.released = 0
        """Times the watch let go."""
        self.last = ""
        """Why it last let go."""
        self._unread = 0.0

    def watch(self, world: World) -> bool:
        """After an idle physics step of ``world``: True when it let go just now."""
        if not world.grasping:
            self._unread = 0.0
            return False
        force = float(np.linalg.norm(world.read_wrench()[:3]))
        if math.isfinite(force):
            self._unread = 0.0
            if force < self.trip_force:
                return False
            why = f"the hand held the part at {force:.0f} N (the limit is {self.trip_force:.0f} N): it let go"
        else:
            self._unread += world.dt
            if self._unread <= self.max_dropped:
                return False
            why = f"the wrist force went unread for {self._unread:.2f} s while the hand held the part: it let go"
        world.open_gripper()
        world.command_joints(world.read_joints())
        self.released += 1
        self.last = why
        log.warning(why)
        return True
