"""One trial of shared-autonomy opening (paper sections "Implementation" and "Shared-autonomy Robot Experiments"):
approach the clicked grasp point, grasp, pull along the current estimate, learn from force and kinematics online,
open to the limit, close again.

States (:data:`pipeline.control.states.TRANSITIONS`; the controller refuses a change of state not listed)::

    APPROACH -> GRASP: at the grasp pose
    GRASP    -> PULL: the fingers hold the handle
    PULL     -> REGRASP: the arm can follow a revolute part no further, or the fingers slipped
    REGRASP  -> PULL: holding the handle again, turned about the axis
    PULL     -> HOLD: opened, when configured to hold open
    HOLD     -> PULL: request_close()
    PULL     -> CLOSE: opened: the range, the joint's stop or the workspace edge
    CLOSE    -> REGRASP: as while pulling
    REGRASP  -> CLOSE: as while pulling
    PULL     -> RELEASE: opened, when not configured to close
    CLOSE    -> RELEASE: closed
    RELEASE  -> SUCCEEDED: the fingers open and the hand backs away
    APPROACH -> FAILED: a Failure
    GRASP    -> FAILED: a Failure
    PULL     -> FAILED: a Failure
    REGRASP  -> FAILED: a Failure
    HOLD     -> FAILED: a Failure
    CLOSE    -> FAILED: a Failure
    RELEASE  -> FAILED: a Failure

PULL and CLOSE are admittance motions (:meth:`OpeningController._admittance`) that end on an event
(:mod:`pipeline.control.events`) as an :class:`~pipeline.control.states.Outcome`. Opening, a blocked pull before the
part moved (the whole wrist force held near the threshold) becomes a one-sided force factor; the hand returns to the
grasp pose and pulls along the re-solved estimate -- or, if that is within ``explore_cone`` of a pull already
refused, along the likeliest direction the estimate's covariance still allows (:mod:`pipeline.control.explore`),
until the part moves (bounded tries). Once moving, a kinematic measurement every 2 mm / 0.5 deg re-solves the
estimate the pull follows; a stop soon after the start is a force factor too (``early_stop``); a slip or, on a
revolute part, the workspace edge leads to REGRASP; the configured range, the joint's stop (no progress at the
threshold) or the workspace edge ends the opening. Any state may end in FAILED with a
:class:`~pipeline.control.states.Failure`: no motion after the allowed force factors, IK infeasible, force limit,
timeout, lost sensors, or the operator's request_stop() (the arm halts and holds where it is, still grasping). The
force limit and the sensor dropout timeouts hold in every state, the approach and the hold included; an unexpected
error relaxes the arm and lets go before it is raised on.

Motion is an admittance controller around the estimate. The commanded hand pose moves at the opening speed along
the estimated screw at the hand (feed-forward), and yields to the measured wrist wrench everywhere else: a force
across the estimated motion or a torque moves the command with it. When the estimate is wrong -- a drawer-like
pull on a hinged door -- the door's own constraint steers the hand onto its true arc, and kinematics see the arc.
Along the estimated motion the pull regulates its speed on the resistance: full speed below ``pull_force``,
slowing to a halt at ``force_threshold`` and backing off above it, so the commanded force stays bounded.

A fixed-base arm holding a wide door rigidly runs out of wrist range long before the door is open (a fridge door
turns its handle through 110 degrees). A person would shift their grip; so does the controller: it plans, with its
own kinematics and the current estimate, the grasp turned about the joint's axis through the grasp point that lets
it follow the estimated motion furthest, and takes hold there. The part keeps still while the hand is off it, so
the hand's pose before letting go and after taking hold again give the new grasp's offset from the first one;
every later measurement is mapped through it into the first grasp frame B, and the estimator never notices.

Blocked pulls are recorded as one-sided force factors ("the part cannot move along -F"): a plane constraint would
also forbid the opposite direction, which is the one a sliding door runs on when the first lateral guess had the
wrong sign (docs/design.md, the sliding door).
"""

from __future__ import annotations

import enum
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from pipeline import screw
from pipeline.control.admittance import admittance_command
from pipeline.control.events import (
    BlockedDetector,
    Event,
    Sample,
    SlipDetector,
    StallDetector,
    WorkspaceEdgeDetector,
)
from pipeline.control.explore import next_pull_direction
from pipeline.control.motion import (
    ArmKinematics,
    DifferentialIK,
    IKConfig,
    MotionError,
    move_to_pose,
    plan_regrasp,
    pose_error,
    pre_grasp_pose,
)
from pipeline.control.states import Failure, Outcome, TrialState, allowed
from pipeline.estimation.estimator import ArticulationEstimate, EstimatorConfig
from pipeline.estimation.journal import EstimatorJournal, Sink
from pipeline.perception.prior import AffordancePrior
from pipeline.robot_interface import RobotInterface

__all__ = ["ControllerConfig", "Failure", "OpeningController", "Outcome", "StepRecord", "TrialResult", "TrialState"]

log = logging.getLogger("ajar.controller")


@dataclass(frozen=True)
class ControllerConfig:
    """Trial settings. Speeds and forces are of the grasp point."""

    approach_distance: float = 0.1
    """[m] pre-grasp stand-off along the approach axis."""
    approach_time: float = 1.0
    """[s] per approach segment (pre-grasp, grasp)."""
    working_posture: tuple[float, ...] | None = (0.0, 0.6, 0.0, -1.4, 0.0, 1.1, 0.0)
    """[rad] the approach's IK starts from (and its redundancy rests at) this posture -- the iiwa's elbow up, hand
    forward -- rather than wherever the arm waits (raised out of the camera's view); None: where it waits."""
    opening_speed: float = 0.06
    """[m/s] speed of the grasp point along the estimated motion."""
    closing_speed: float = 0.1
    """[m/s] same, closing."""
    revolute_range: float = math.radians(130)
    """[rad] the configured range of a revolute joint: opening stops here if no joint limit stops it first."""
    prismatic_range: float = 0.7
    """[m] the same for a prismatic joint (outside drawers slide out 0.55-0.7 m: nearly their depth)."""
    pull_force: float = 10.0
    """[N] resistance along the estimated motion below which the pull goes at full speed."""
    force_threshold: float = 20.0
    """[N] resistance at which the pull stops advancing (and backs off above it): held here without motion
    means blocked (before the part moved) or the joint limit (after)."""
    max_force: float = 60.0
    """[N] the wrist force must never exceed this: at force_trip of it the arm relaxes where it is and the trial
    fails."""
    force_trip: float = 0.85
    """The arm relaxes (and the trial fails) once the wrist force reaches this fraction of max_force: a force
    spike keeps rising for a few steps after it is read."""
    compliance: float = 0.01
    """[m/s per N] admittance of the commanded hand position to the wrist force across the estimated motion."""
    rot_compliance: float = 0.05
    """[rad/s per N m] admittance of the commanded hand orientation to the wrist torque."""
    blocked_time: float = 0.3
    """[s] the wrist force held near the threshold this long before the part moved: blocked."""
    blocked_fraction: float = 0.8
    """'Near the threshold' is above this fraction of it (the whole force, not only its part against the pull: a
    part held every way pushes back across the pull too)."""
    blocked_hold: float = 2.0
    """[s] the force near the threshold this long before the part moved is a blocked pull even with the hand not
    still (a jammed grasp swinging it; pipeline.control.events.BlockedDetector)."""
    blocked_spike: float = 40.0
    """[N] one wrist force sample this large before the part moved is a blocked pull at once (below the trip,
    force_trip * max_force)."""
    explore_cone: float = 45.0
    """[deg] after a blocked pull, the next pull is at least this far from every pull the part did not follow
    (pipeline.control.explore)."""
    early_stop: tuple[float, float] = (math.radians(10.0), 0.03)
    """[rad, m] (revolute, prismatic) a stop against the pull before the part opened this far along the estimate is
    the estimate pulling the wrong way, not the joint's end: it becomes a force factor where the hand is, and the
    pull goes on along the re-solved estimate (bounded by max_force_factors)."""
    max_held_probes: int = 3
    """Before the part moved, this many suspected slips in a row that a probe found held (the force swinging at
    a part that gives nowhere) end the pull as blocked."""
    moved_distance: float = 0.005
    """[m] the grasp point moved this far from the grasp pose: the part is opening."""
    stall_time: float = 0.5
    """[s] once moving: no progress for this long means the joint limit (the pull regulates the force meanwhile)."""
    stall_distance: float = 0.002
    """[m] 'no progress' is moving less than this over stall_time."""
    measure_distance: float = 0.002
    """[m] a kinematic measurement every this much motion of the grasp point..."""
    measure_angle: float = math.radians(0.5)
    """[rad] ... or this much rotation of the hand."""
    max_force_factors: int = 6
    """Force factors (blocked pulls and early stops) allowed before the trial fails with NO_MOTION."""
    max_joint_speed: float = 0.5
    """[rad/s] the hand slows down so that no joint moves faster than this (a wrist near a singularity would
    otherwise spin fast, lag its command and shake the grasp)."""
    min_speed_scale: float = 0.2
    """Slowed below this fraction of the speed by max_joint_speed: the arm is at a singularity, the edge of its
    workspace (re-grasp, or end the motion there)."""
    pinned_time: float = 0.2
    """[s] a joint held at its limit this long while moving, the wrist force passing force_threshold meanwhile:
    the hand pulls against the joint's stop, the edge of the workspace."""
    max_tracking_error: float = 0.03
    """[m] the IK's commanded hand lagging the admittance command by more than this: the edge of the workspace."""
    max_regrasps: int = 2
    """Times a revolute part may be taken hold of again when the arm can follow it no further, per direction
    (opening, closing); 0 disables re-grasping."""
    regrasp_rotations: tuple[float, ...] = tuple(math.radians(a) for a in (-60.0, -30.0, 0.0, 30.0, 60.0))
    """[rad] grasp rotations about the joint axis, from the first grasp, a re-grasp chooses from (a hand on a bar
    can turn about 60 degrees either way before its fingers meet the panel)."""
    regrasp_min_gain: float = math.radians(5)
    """[rad] a re-grasp must let the arm follow the estimate at least this much further."""
    regrasp_back_off: tuple[float, ...] = (0.0, math.radians(6), math.radians(12))
    """[rad] if no re-grasp can be planned where the arm stopped, bring the part back by each of these (total)
    and plan again: at the very edge of its workspace the arm may not be able to back its hand off the handle."""
    closed_distance: float = 0.004
    """[m] closing ends when the grasp point is back this close to the grasp pose."""
    close_after_opening: bool = True
    """Close the part again after opening it (the paper's trials open and close)."""
    hold_open: bool = False
    """After opening, hold the part open until request_close() (the operator's Close) instead of closing at once
    (or releasing, without close_after_opening). The wait does not count toward the timeout."""
    slip_min_force: float = 4.0
    """[N] a slip is only looked for once the wrist force has reached this (below it a grip does not slip)."""
    slip_window: float = 0.15
    """[s] a slip: the wrist force falls, within this long, from its peak ..."""
    slip_drop: float = 0.25
    """... to below this fraction of it, while the hand is pulling (the fingers came off the handle)."""
    slip_force_margin: float = 0.75
    """After a slip at peak force F the pull stops advancing at this fraction of F (the grip's strength), or of the
    force it stopped at before, if lower."""
    slip_slow_down: float = 0.7
    """... and goes this much slower (a part stopping dead at its limit overshoots the force less)."""
    max_slips: int = 4
    """Slips re-grasped before the trial fails with SLIPPED."""
    slip_retreat: float = 0.04
    """[m] after a slip the hand backs this far off the handle along its approach axis before taking hold again."""
    probe_distance: float = 0.005
    """[m] a suspected slip is probed by moving the commanded hand this far across the estimated motion and back
    (a held part resists it: the arm's own stiffness at the hand gives several newtons) ..."""
    probe_time: float = 0.1
    """[s] ... over this long each way ..."""
    probe_force: float = 2.0
    """[N] ... and the hand counts as free when the part resisted the probe less than this (the probe stops going out
    once it resists twice this: it must not itself pull the fingers off a weak grip)."""
    probe_holdoff: float = 1.0
    """[s] after a probe found the part held, no other for this long (the pull's own force swings meanwhile)."""
    max_dropped_time: float = 0.25
    """[s] joint or wrist-force readings missing this long in a row: the trial fails with SENSOR_LOST."""
    timeout: float = 90.0
    """[s] of robot time for the whole trial."""
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"ControllerConfig.{name} must be a finite number >= 0, got {value}")
        if not 0 < self.pull_force < self.force_threshold < self.force_trip * self.max_force:
            raise ValueError(
                "ControllerConfig needs 0 < pull_force < force_threshold < force_trip * max_force, got "
                f"{self.pull_force}, {self.force_threshold}, {self.force_trip} * {self.max_force}"
            )
        if not 0 < self.force_trip <= 1:
            raise ValueError(f"ControllerConfig.force_trip must be in (0, 1], got {self.force_trip}")
        if not self.force_threshold < self.blocked_spike < self.force_trip * self.max_force:
            raise ValueError(
                f"ControllerConfig.blocked_spike must lie between force_threshold ({self.force_threshold} N) and the "
                f"trip ({self.force_trip} * {self.max_force} N), got {self.blocked_spike}"
            )
        for name in ("opening_speed", "closing_speed", "approach_time", "timeout", "measure_distance", "slip_window"):
            if getattr(self, name) <= 0:
                raise ValueError(f"ControllerConfig.{name} must be > 0, got {getattr(self, name)}")
        if not all(0 < v < 1 for v in (self.slip_drop, self.slip_force_margin, self.slip_slow_down)):
            raise ValueError("ControllerConfig.slip_drop, slip_force_margin and slip_slow_down must be in (0, 1)")


@dataclass(frozen=True)
class StepRecord:
    """One estimate update, as observers (the app, the per-step log) see it."""

    time: float
    """[s] robot time since the trial started."""
    state: TrialState
    twist: np.ndarray
    """(6,) xi = (v, omega) in the grasp frame B."""
    twist_std: np.ndarray
    """(6,) one-sigma marginal std of xi's components, the factor graph's (see band_std for the bound drawn)."""
    joint_type: screw.JointType
    axis_direction_world: np.ndarray
    """(3,) rotation axis or sliding direction."""
    axis_point_world: np.ndarray
    """(3,) [m] a point on a revolute axis (the grasp point for prismatic)."""
    theta: float
    """[rad or m] latest configuration along the estimate."""
    force: float
    """[N] wrist force magnitude."""
    force_factors: int
    kinematic_measurements: int
    solve_ms: float
    """[ms] wall time of the solve."""
    T_world_base: np.ndarray
    """(4, 4) the grasp frame B the twist is expressed in."""
    twist_covariance: np.ndarray
    """(6, 6) marginal covariance of the twist (v, omega)."""
    band_covariance: np.ndarray | None = None
    """(6, 6) the calibrated band about the twist (ArticulationEstimate.band_covariance); None: the marginal."""
    band_std: np.ndarray | None = None
    """(6,) one-sigma std of the calibrated band: 3 of it is the bound the app draws; None: from band_covariance."""

    def __post_init__(self) -> None:
        if self.band_covariance is None:
            object.__setattr__(self, "band_covariance", np.asarray(self.twist_covariance))
        if self.band_std is None:
            object.__setattr__(self, "band_std", np.sqrt(np.clip(np.diag(self.band_covariance), 0, None)))


@dataclass(frozen=True)
class TrialResult:
    state: TrialState
    """SUCCEEDED or FAILED."""
    reason: str
    """What ended the trial (a Failure's text, or how opening ended)."""
    failure: Failure | None
    estimate: ArticulationEstimate | None
    log: list[StepRecord]
    force_factors: int
    max_force: float
    """[N] largest wrist force measured during the trial."""
    duration: float
    """[s] robot time."""
    time_to_open: float | None
    """[s] robot time from grasping to the end of the opening."""
    opened_theta: float | None
    """[rad or m] configuration along the final estimate where opening ended."""
    regrasps: int = 0
    """Times the hand let go and took hold again (opening and closing together)."""
    slips: int = 0
    """Slips detected (each re-grasped, or the last one ended the trial)."""
    dropped_readings: int = 0
    """Joint and wrist-force readings that did not arrive (NaN) and were skipped."""


class _TrialEndedError(Exception):
    """Ends the trial from wherever it is (a motion's step callback, a sensor read): the one way stop, timeout, the
    force trip and lost sensors travel to :meth:`OpeningController._run`."""

    def __init__(self, failure: Failure, detail: str = "") -> None:
        super().__init__(failure.value + (f": {detail}" if detail else ""))
        self.failure, self.detail = failure, detail


@dataclass(frozen=True)
class _MotionEnd:
    """How one admittance motion ended (:meth:`OpeningController._admittance`), with what the motion learned."""

    outcome: Outcome | Failure
    q_cmd: np.ndarray
    """(7,) [rad] the commanded joints where it ended."""
    estimate: ArticulationEstimate
    """The estimate the motion followed last (a solve during it replaces the one it started with)."""
    force: np.ndarray | None = None
    """BLOCKED and LIMIT: (3,) [N] world, the force the part pushed back with -- blocked, the mean over the blocked
    window (or the strongest while probes found it held); at a limit, the force when the hand stalled (an early
    stop's force factor)."""
    direction: np.ndarray | None = None
    """BLOCKED: (3,) world, the pull's last direction (the one the part did not follow)."""
    slip: Event | None = None
    """SLIP: the slip detector's event (the force peak it fell from, and when)."""


class SlipRecovery(enum.Enum):
    RESUMED = "resumed"
    """Holding the handle again where the part was before the slip."""
    STOPPED = "stopped"
    """Slipped again where the last slip left the part: it goes no further."""


class OpeningController:
    """Runs one trial on ``robot``. ``T_world_grasp`` (4, 4) is the grasp frame at the clicked handle (tool z along
    the approach); ``prior`` the vision's affordance prediction, or None for kinematics and force alone.
    ``observer(record)`` is called after every estimate update. ``recorder(event, **fields)`` (an episode's
    :meth:`pipeline.recording.episode.EpisodeWriter.write`) gets every estimator input and solve, the state changes and
    the result as they happen; hand it a :class:`pipeline.recording.episode.RecordingRobot` as ``robot`` to record the
    robot's measurements and commands too."""

    def __init__(
        self,
        robot: RobotInterface,
        kinematics: ArmKinematics,
        T_world_grasp: np.ndarray,
        prior: AffordancePrior | None,
        *,
        config: ControllerConfig | None = None,
        observer: Callable[[StepRecord], None] | None = None,
        recorder: Sink | None = None,
    ) -> None:
        self.robot, self.kin = robot, kinematics
        self.T_world_grasp = screw.check_rigid_transform(T_world_grasp, "T_world_grasp")
        self.prior = prior
        self.config = config if config is not None else ControllerConfig()
        self.observer = observer
        self.recorder = recorder
        self.ik = DifferentialIK(kinematics)
        self.estimator: EstimatorJournal | None = None
        self.log: list[StepRecord] = []
        self._now = 0.0
        self._state = None
        self.state = TrialState.APPROACH
        self._force_factors = 0
        self._max_force = 0.0
        self._stop_requested = False
        self._close_requested = False
        self._held = 0.0  # [s] robot time spent holding the part open (not counted toward the timeout)
        self._plan_ik = DifferentialIK(kinematics, IKConfig(dt=1 / 30))  # coarse steps: lookahead, not control
        self._T_ee_first = np.eye(4)  # the first grasp frame seen from the hand (identity until a re-grasp)
        self._rotation = 0.0  # [rad] the held grasp's rotation about the joint axis from the first grasp
        self._regrasps = self._regrasps_total = 0
        self._moved = False  # the part has moved since the grasp
        # lowered by slips:
        self._force_threshold, self._pull_force = self.config.force_threshold, self.config.pull_force
        self._slips = 0
        self._dropped = 0  # joint and wrench readings that did not arrive
        self._last_joints: np.ndarray | None = None
        self._last_wrench = np.zeros(6)
        self._wrench_time = -np.inf  # [s] robot time of the last wrench read (the force limit holds every step)
        self._wrench_ok_time = 0.0  # [s] robot time of the last wrench reading that arrived
        self._last_pose: np.ndarray | None = None
        self._measured: list[tuple[float, float, np.ndarray]] = []  # per kinematic measurement: (t, |F|, T_first)
        self._blocked_directions: list[np.ndarray] = []  # (3,) world: the pulls the part did not follow
        self._slip_pose: np.ndarray | None = None  # where the last slip left the part (the first grasp frame)
        self._slip_speed = 1.0  # the pull's speed, scaled down by each slip

    @property
    def state(self) -> TrialState:
        return self._state

    @state.setter
    def state(self, value: TrialState) -> None:
        if value != self._state:
            if self._state is not None and not allowed(self._state, value):
                raise RuntimeError(f"the controller went {self._state.name} -> {value.name}, which is not in "
                                   "pipeline.control.states.TRANSITIONS: a bug in the controller")  # fmt: skip
            self._record("state", t=self._now, state=value)
        self._state = value

    def _record(self, event: str, **fields) -> None:
        if self.recorder is not None:
            self.recorder(event, **fields)

    def request_stop(self) -> None:
        """End the trial at the next control step, from any thread: the arm halts and holds where it is (keeping
        its grasp, if any); the trial fails with Failure.STOPPED."""
        self._stop_requested = True

    def request_close(self) -> None:
        """From any thread: end the opening where it is now (or the HOLD) and close the part. Ignored before the
        part is grasped or once closing."""
        self._close_requested = True

    # ------------------------------------------------------------------------------------------------ run
    def run(self) -> TrialResult:
        """Run the trial to its end (SUCCEEDED or FAILED) and return what happened. Whatever goes wrong inside -- a
        solver error, a recorder that cannot write -- the arm relaxes and lets go before the error goes on."""
        try:
            result = self._run()
        except BaseException:
            try:
                self._relax()
            except Exception:  # noqa: BLE001 -- the first error is the one to report
                log.exception("relaxing the arm after an error failed too")
            raise
        self._record(
            "result",
            t=self._now,
            state=result.state,
            reason=result.reason,
            failure=result.failure,
            force_factors=result.force_factors,
            max_force=result.max_force,
            duration=result.duration,
            time_to_open=result.time_to_open,
            opened_theta=result.opened_theta,
            regrasps=result.regrasps,
        )
        return result

    def _run(self) -> TrialResult:
        c = self.config
        estimate, time_to_open, opened_theta = None, None, None
        try:
            if self.prior is not None:
                self._preview()
            q_cmd = self._read_joints()
            pre = pre_grasp_pose(self.T_world_grasp, c.approach_distance)
            posture = None if c.working_posture is None else np.asarray(c.working_posture, dtype=np.float64)
            q_cmd = move_to_pose(self.robot, self.ik, q_cmd, pre, c.approach_time, on_step=self._tick, q_start=posture)
            q_cmd = move_to_pose(self.robot, self.ik, q_cmd, self.T_world_grasp, c.approach_time, on_step=self._tick)
            self.state = TrialState.GRASP
            if not self.robot.close_gripper():
                return self._finish(Failure.GRASP_FAILED)
            # B is where the hand really is once it holds the handle: the kinematics are relative to it
            T_world_base = self._read_pose()
            self._q_grasp = self._q_first_grasp = q_cmd.copy()
            self.estimator = EstimatorJournal(T_world_base, c.estimator, self._record, "trial")
            if self.prior is not None:
                self.estimator.add_affordance(self.prior.points_world, self.prior.flow_world, self.prior.std_world,
                                              self.prior.rival_flows_world)  # fmt: skip
            self.state = TrialState.PULL
            t_grasped = self._now
            estimate = self._solve(0.0)
            outcome, q_cmd, estimate = self._follow(q_cmd, T_world_base, estimate, closing=False)
            time_to_open = self._now - t_grasped
            opened_theta = self._theta_along(estimate, self._T_world_first())
            if isinstance(outcome, Failure):
                self._relax()
                return self._finish(outcome, estimate, time_to_open, opened_theta)
            if c.hold_open and not self._close_requested:
                self._hold(q_cmd)
            if c.close_after_opening or self._close_requested:
                self.state = TrialState.CLOSE
                self._regrasps = 0
                closed, q_cmd, estimate = self._follow(q_cmd, T_world_base, estimate, closing=True)
                if closed in (Failure.SLIPPED, Failure.REGRASP_FAILED):
                    self._relax()
                    return self._finish(closed, estimate, time_to_open, opened_theta)
            self.state = TrialState.RELEASE
            self.robot.open_gripper()
            reason = outcome.value + self._retreat(q_cmd)
            self.state = TrialState.SUCCEEDED
            return TrialResult(
                TrialState.SUCCEEDED, reason, None, estimate, self.log, self._force_factors, self._max_force,
                self._now, time_to_open, opened_theta, self._regrasps_total, self._slips, self._dropped,
            )  # fmt: skip
        except (MotionError, _TrialEndedError) as err:
            failure = err.failure if isinstance(err, _TrialEndedError) else Failure.IK_INFEASIBLE
            if failure is Failure.STOPPED:  # halt here; the grasp (if any) holds
                q = self._latest_joints()
                if q is not None:
                    self.robot.command_joints(q)
                self.robot.step()
            else:
                self._relax()
            detail = str(err) if isinstance(err, MotionError) else err.detail
            return self._finish(failure, estimate, time_to_open, opened_theta, detail=detail)

    def _follow(self, q_cmd: np.ndarray, T_world_base: np.ndarray, estimate: ArticulationEstimate, closing: bool):
        """Open (or close) the part to the end: admittance motions, a slip re-grasped, the workspace edge
        re-grasped on a revolute part, and, opening, a blocked pull turned into a force factor and pulled again.
        Returns (how it ended: an Outcome or a Failure, q_cmd, estimate). Closing, every outcome but a slip or the
        workspace edge ends the motion (so does a hand on the estimated axis, which has nothing to follow back)."""
        c = self.config
        guide = None  # after a blocked pull: a pull along another direction, until the part moves (a solve)
        while True:
            end = self._admittance(q_cmd, T_world_base, guide if guide is not None else estimate, closing)
            outcome, q_cmd, followed = end.outcome, end.q_cmd, end.estimate
            if followed is not guide:  # solved meanwhile: the estimate leads again
                estimate, guide = followed, None
            if outcome is Outcome.SLIP:
                recovered, q_cmd, estimate = self._recover_slip(q_cmd, T_world_base, end.slip)
                if isinstance(recovered, Failure):
                    return recovered, q_cmd, estimate
                if recovered is SlipRecovery.STOPPED and closing:  # slipped twice at one place: it closes no further
                    return Outcome.CLOSED, q_cmd, estimate
                if recovered is SlipRecovery.STOPPED and self._moved:  # ... opening, after moving: the limit
                    return Outcome.LIMIT_SLIPPED, q_cmd, estimate
                continue
            if outcome is Outcome.WORKSPACE:
                regrasped, q_cmd = self._regrasp(q_cmd, estimate, closing=closing)
                if isinstance(regrasped, Failure):
                    return regrasped, q_cmd, estimate
                if regrasped:
                    continue
                return outcome, q_cmd, estimate
            early = not closing and outcome is Outcome.LIMIT and self._opened(estimate) < self._early_stop(estimate)
            if early and self._force_factors < c.max_force_factors:
                # stopped soon after it started: the pull, not the joint, is wrong -- learn where the hand is
                self._record("early_stop", t=self._now, opened=self._opened(estimate))
                estimate = self._add_force_factor(end.force, (self._last_pose @ self._T_ee_first)[:3, 3])
                continue
            if outcome is not Outcome.BLOCKED:
                return outcome, q_cmd, estimate
            if self._force_factors >= c.max_force_factors:
                return Failure.NO_MOTION, q_cmd, estimate
            # the whole reaction force is the force factor; the next pull is the likeliest one not yet refused
            self._blocked_directions.append(end.direction)
            estimate = self._add_force_factor(end.force, T_world_base[:3, 3])
            q_cmd = self._return_to(q_cmd, T_world_base)
            direction = next_pull_direction(estimate, self._blocked_directions, c.explore_cone)
            if direction is None:
                return Failure.NO_MOTION, q_cmd, estimate
            guide = _prismatic_guide(estimate, direction)
            self._record("explore", t=self._now, direction=direction, follows_estimate=guide is None)

    def _admittance(self, q_cmd: np.ndarray, T_world_base: np.ndarray, estimate: ArticulationEstimate, closing: bool):
        """Move along the estimate (opening, or back toward theta = 0 when ``closing``) under admittance control
        (:func:`pipeline.control.admittance.admittance_command`) until an event ends the motion. Returns how it
        ended (:class:`_MotionEnd`: an Outcome or Failure.NO_MOTION, with what it learned)."""
        c, dt = self.config, self.robot.dt
        sign = -1.0 if closing else 1.0
        speed = self._slip_speed * (c.closing_speed if closing else c.opening_speed)
        p_base = T_world_base[:3, 3]
        T_cmd = self.kin.T_world_ee(q_cmd)
        T_last_measured = self._T_world_first()
        moving = closing or self._moved
        slip = SlipDetector(self._now, window=c.slip_window, min_force=c.slip_min_force, drop=c.slip_drop,
                            holdoff=c.probe_holdoff)  # fmt: skip
        blocked = BlockedDetector(threshold=self._force_threshold, fraction=c.blocked_fraction, time=c.blocked_time,
                                  hold=c.blocked_hold, spike=c.blocked_spike)  # fmt: skip
        stall = StallDetector(self._now, T_last_measured[:3, 3], time=c.stall_time, distance=c.stall_distance,
                              pull_force=self._pull_force)  # fmt: skip
        edge = WorkspaceEdgeDetector(
            self.kin.lower, self.kin.upper, margin=self.ik.config.limit_margin + 0.005,
            min_speed_scale=c.min_speed_scale, pinned_time=c.pinned_time, threshold=self._force_threshold,
            max_tracking_error=c.max_tracking_error,
        )  # fmt: skip
        speed_scale, dropped_for = 1.0, 0.0
        held_probes, strongest, direction = 0, np.zeros(3), np.zeros(3)  # the largest force, the last pull direction
        self.ik.start_motion(self._q_grasp)  # the posture at the grasp: where the redundant arm returns when closing
        while True:
            if self._close_requested and not closing:
                return _MotionEnd(Outcome.CLOSE_REQUESTED, q_cmd, estimate)
            wrench = self._read_wrench()
            force = wrench[:3]
            force_norm = float(np.linalg.norm(force))
            if force_norm > np.linalg.norm(strongest):
                strongest = force.copy()
            reading = self.robot.read_T_world_ee()
            fresh = bool(np.all(np.isfinite(reading)))
            if fresh:
                T_now, dropped_for = reading, 0.0
                self._last_pose = reading
            else:  # the joint reading did not arrive: carry on from the last one, measure nothing from it
                T_now, dropped_for = self._last_pose, dropped_for + dt
                self._dropped += 1
                if dropped_for > c.max_dropped_time:
                    raise _TrialEndedError(Failure.SENSOR_LOST, "the joints")
            p_now = T_now[:3, 3]
            # a slip? Then a probe across the estimated motion tells a free hand from a held part
            event = slip.update(Sample(self._now, dt, force, p_now, moving))
            if event is not None:
                free, q_cmd = self._probe(q_cmd, T_cmd, estimate)
                if free:
                    return _MotionEnd(Outcome.SLIP, q_cmd, estimate, slip=event)
                slip.held(self._now, event)
                stall.restart(self._now, T_now[:3, 3])
                held_probes += 1
                if not moving and held_probes >= c.max_held_probes:  # the force swings at a part giving nowhere
                    return _MotionEnd(Outcome.BLOCKED, q_cmd, estimate, force=strongest, direction=direction)
                continue
            T_first = T_now @ self._T_ee_first  # the first grasp frame, where the part has carried it
            p_first = T_first[:3, 3]
            # a kinematic measurement every measure_distance / measure_angle of motion, then re-solve
            if moving and fresh:
                rotation = np.linalg.norm(pose_error(T_last_measured, T_first)[3:])
                moved = np.linalg.norm(p_first - T_last_measured[:3, 3])
                if moved >= c.measure_distance or rotation >= c.measure_angle:
                    self.estimator.add_kinematic(T_first)
                    self._measured.append((self._now, force_norm, T_first))
                    T_last_measured = T_first
                    estimate = self._solve(force_norm)
            elif np.linalg.norm(p_first - p_base) > c.moved_distance:
                moving = self._moved = True
            # the estimated motion at the hand, per unit of theta, oriented to open (or close)
            xi_world = screw.adjoint(estimate.T_world_base) @ estimate.twist
            v_hand = screw.point_velocity(xi_world, p_now)
            v_norm = float(np.linalg.norm(v_hand))
            if v_norm < 1e-6:  # the hand sits on the estimated axis: nothing to follow
                return _MotionEnd(Failure.NO_MOTION, q_cmd, estimate)
            if not closing and self._theta_along(estimate, T_first) >= self._range(estimate):
                return _MotionEnd(Outcome.RANGE, q_cmd, estimate)
            if closing and np.linalg.norm(p_first - p_base) < c.closed_distance:
                return _MotionEnd(Outcome.CLOSED, q_cmd, estimate)
            direction = sign * v_hand / v_norm
            command = admittance_command(
                direction, v_norm, sign * xi_world[3:], wrench, speed=speed_scale * speed,
                threshold=self._force_threshold, pull_force=self._pull_force, compliance=c.compliance,
                rot_compliance=c.rot_compliance,
            )  # fmt: skip
            sample = Sample(self._now, dt, force, p_now, moving, resistance=command.resistance)
            if (event := blocked.update(sample)) is not None:
                return _MotionEnd(Outcome.BLOCKED, q_cmd, estimate, force=event.force, direction=direction)
            if (event := stall.update(sample)) is not None:
                if closing:
                    return _MotionEnd(Outcome.CLOSED, q_cmd, estimate)
                # pulled against: the part's limit; without resistance: the arm cannot go on
                outcome = Outcome.LIMIT if event.resisted else Outcome.WORKSPACE
                return _MotionEnd(outcome, q_cmd, estimate, force=force)
            v_cmd, omega_cmd = command.velocity, command.angular_velocity
            T_cmd[:3, 3] += v_cmd * dt
            T_cmd[:3, :3] = screw.exp(np.r_[0.0, 0.0, 0.0, omega_cmd], dt)[:3, :3] @ T_cmd[:3, :3]
            q_dot, _ = self.ik.step(q_cmd, T_cmd, np.concatenate([v_cmd, omega_cmd]))
            q_cmd = q_cmd + q_dot * dt
            # near a wrist singularity a slow hand needs fast joints, which lag and shake the grasp: slow down
            joint_speed = float(np.abs(q_dot).max())
            speed_scale = min(1.0, c.max_joint_speed / max(joint_speed, 1e-9), speed_scale * 1.05)
            tracking = float(np.linalg.norm(self.kin.T_world_ee(q_cmd)[:3, 3] - T_cmd[:3, 3]))
            sample = replace(sample, speed_scale=speed_scale, q_cmd=q_cmd, tracking_error=tracking)
            if (event := edge.update(sample)) is not None:
                self._record("workspace_edge", t=self._now, detail=event.detail)
                return _MotionEnd(Outcome.WORKSPACE, q_cmd, estimate)
            self.robot.command_joints(q_cmd, q_dot)
            self._step()

    def _recover_slip(self, q_cmd: np.ndarray, T_world_base: np.ndarray, slip: Event):
        """The fingers came off the handle (:meth:`_admittance` returned Outcome.SLIP). The kinematic measurements since
        the force reached its pre-slip level are the hand sliding, not the part moving: the estimator is rebuilt
        without them. The part is where the last measurement before them put it; the hand takes hold of the
        handle there again, and from now on the pull stops advancing below the force the grip gave way at.
        Returns (SlipRecovery.RESUMED; STOPPED when it slipped where the last slip left the part, which therefore
        goes no further; or a Failure -- q_cmd, estimate)."""
        c = self.config
        self._slips += 1
        peak, t_peak = slip.peak, slip.t_peak
        keep = len(self._measured)
        while keep > 0 and self._measured[keep - 1][0] > t_peak:  # after the fall: the hand came free
            keep -= 1
        while keep > 0 and self._measured[keep - 1][1] >= 0.8 * peak:  # at the peak: the fingers were sliding
            keep -= 1
        T_first_kept = self._measured[keep - 1][2] if keep > 0 else T_world_base
        self._record("slip", t=self._now, peak_force=peak, dropped_measurements=len(self._measured) - keep,
                     T_world_first=T_first_kept, slips=self._slips)  # fmt: skip
        self.robot.open_gripper()  # whatever the fingers still touch, let go before moving
        # slipping again where the last slip left the part: it stops there (its limit, or it is stuck)
        again = self._slip_pose is not None and np.linalg.norm(T_first_kept[:3, 3] - self._slip_pose[:3, 3]) < 0.01
        self._slip_pose = T_first_kept
        if self._slips > c.max_slips and not again:
            return Failure.SLIPPED, q_cmd, self._solve(peak)
        self.estimator.rollback(keep, t=self._now)
        del self._measured[keep:]
        self._moved = keep > 0
        estimate = self._solve(peak)
        self._force_threshold = c.slip_force_margin * min(self._force_threshold, peak)
        self._pull_force = min(self._pull_force, 0.5 * self._force_threshold)
        self._slip_speed *= c.slip_slow_down
        resumed, self.state = self.state, TrialState.REGRASP
        T_now = self._read_pose()
        T_target = T_first_kept @ screw.inverse_transform(self._T_ee_first)  # the held grasp, on the part as it is
        # back off the handle and come in again along the approach axis; at the edge of the workspace (a drawer
        # pulled out to its stop) the arm may manage neither way-point: then straight to the grasp
        for waypoint in (pre_grasp_pose(T_now, c.slip_retreat), pre_grasp_pose(T_target, c.slip_retreat)):
            try:
                q_cmd = move_to_pose(self.robot, self.ik, q_cmd, waypoint, c.approach_time / 2, on_step=self._tick)
            except MotionError:  # raised before the arm moves: it stays where it is
                continue
        q_cmd = move_to_pose(self.robot, self.ik, q_cmd, T_target, c.approach_time, on_step=self._tick)
        if not self._take_hold(q_cmd, T_first_kept, resumed):
            return Failure.REGRASP_FAILED, q_cmd, estimate
        return (SlipRecovery.STOPPED if again else SlipRecovery.RESUMED), q_cmd, estimate

    def _probe(self, q_cmd: np.ndarray, T_cmd: np.ndarray, estimate: ArticulationEstimate):
        """Is the hand still holding the part? The articulation model says a held handle cannot move across the
        estimated motion: move the commanded hand probe_distance across it (the most vertical such direction) and
        back, and see whether the wrist feels the part resist. Returns (free: nothing resisted, q_cmd)."""
        c, dt = self.config, self.robot.dt
        p = T_cmd[:3, 3]
        xi_world = screw.adjoint(estimate.T_world_base) @ estimate.twist
        motion = screw.point_velocity(xi_world, p)
        motion = motion / max(np.linalg.norm(motion), 1e-9)
        across = np.array([0.0, 0.0, 1.0]) - motion[2] * motion
        if np.linalg.norm(across) < 0.3:  # a vertical motion: probe along the hand's approach axis instead
            across = T_cmd[:3, 2] - (T_cmd[:3, 2] @ motion) * motion
        across /= np.linalg.norm(across)
        baseline = float(self._read_wrench()[:3] @ across)
        n, hold = max(1, int(round(c.probe_time / dt))), max(1, int(round(0.05 / dt)))
        # out over n steps -- stopping as soon as the part clearly pushes back: a probe must not itself pull the
        # fingers off a weak grip -- held for `hold` steps (the push back is read there), and back
        a, pushed_back, held_early = 0.0, [], False
        self.ik.start_motion(q_cmd)
        for phase, steps in (("out", n), ("hold", hold), ("back", n)):
            if phase == "hold" and held_early:
                continue
            if phase == "back":
                steps = int(np.ceil(a * n - 1e-9))
            for i in range(steps):
                if phase == "out":
                    a = (i + 1) / n
                elif phase == "back":
                    a = max(0.0, a - 1.0 / n)
                target = T_cmd.copy()
                target[:3, 3] = p + a * c.probe_distance * across
                q_dot, _ = self.ik.step(q_cmd, target)
                q_cmd = q_cmd + q_dot * dt
                self.robot.command_joints(q_cmd, q_dot)
                self._step()
                push = baseline - float(self._read_wrench()[:3] @ across)
                if phase == "hold":
                    pushed_back.append(push)
                if phase == "out" and push > 2.0 * c.probe_force:  # clearly held: enough
                    held_early, pushed_back = True, [push]
                    break
        resisted = float(np.mean(pushed_back))
        free = resisted < c.probe_force
        self._record("probe", t=self._now, resisted=resisted, free=free)
        return free, q_cmd

    def _read_wrench(self) -> np.ndarray:
        """(6,) the wrist wrench (the last one for a reading that did not arrive, for up to max_dropped_time: then
        the trial fails with SENSOR_LOST). Keeps the largest force, and trips at force_trip of max_force: the spike
        still rising must stay below the maximum."""
        reading = self.robot.read_wrench()
        self._wrench_time = self._now
        if np.all(np.isfinite(reading)):
            self._last_wrench = reading
            self._wrench_ok_time = self._now
        else:
            self._dropped += 1
            if self._now - self._wrench_ok_time > self.config.max_dropped_time:
                raise _TrialEndedError(Failure.SENSOR_LOST, "the wrist force")
        norm = float(np.linalg.norm(self._last_wrench[:3]))
        self._max_force = max(self._max_force, norm)
        if norm > self.config.force_trip * self.config.max_force:
            raise _TrialEndedError(Failure.FORCE_LIMIT)
        return self._last_wrench

    def _regrasp(self, q_cmd: np.ndarray, estimate: ArticulationEstimate, closing: bool):
        """At the edge of the workspace on a revolute part: plan the grasp, turned about the estimated axis, from
        which the arm can follow the estimate furthest, let go, take hold there, and carry on. Returns (True if it
        re-grasped / False if no re-grasp helps or none is left / a Failure, q_cmd)."""
        c = self.config
        if self._regrasps >= c.max_regrasps or estimate.joint_type != "revolute":
            return False, q_cmd
        xi_world = screw.adjoint(estimate.T_world_base) @ estimate.twist
        xi_world = (-1.0 if closing else 1.0) * xi_world / np.linalg.norm(xi_world[3:])
        backed_off = 0.0
        for back_off in c.regrasp_back_off:
            if back_off > backed_off:  # at the very edge the hand may not even let go: bring the part back first
                target = screw.exp(-xi_world, back_off - backed_off) @ self._read_pose()
                q_cmd = self._return_to(q_cmd, target, duration=(back_off - backed_off) / 0.3)
                backed_off = back_off
            T_now = self._read_pose()
            T_first = T_now @ self._T_ee_first
            theta_now = self._theta_along(estimate, T_first)
            to_go = theta_now if closing else self._range(estimate) - theta_now
            plan = plan_regrasp(
                self._plan_ik, self._read_joints(), T_now, xi_world, to_go, self._rotation, c.regrasp_rotations,
                speed=0.3, approach_distance=c.approach_distance, q_rests=(self._q_first_grasp,),
            )  # fmt: skip
            if plan is not None and plan.reach >= back_off + c.regrasp_min_gain:
                break
        else:
            return False, q_cmd
        resumed, self.state = self.state, TrialState.REGRASP
        self.robot.open_gripper()
        T_new, retreat = plan.T_world_grasp, pre_grasp_pose(T_now, plan.retreat)
        q_cmd = move_to_pose(self.robot, self.ik, q_cmd, retreat, c.approach_time, on_step=self._tick)
        q_cmd = move_to_pose(
            self.robot, self.ik, q_cmd, pre_grasp_pose(T_new, plan.approach), c.approach_time, on_step=self._tick,
            q_start=plan.q_rest,
        )  # fmt: skip
        q_cmd = move_to_pose(self.robot, self.ik, q_cmd, T_new, c.approach_time, on_step=self._tick)
        if not self._take_hold(q_cmd, T_first, resumed):
            return Failure.REGRASP_FAILED, q_cmd
        self._rotation = plan.rotation
        self._regrasps += 1
        return True, q_cmd

    def _take_hold(self, q_cmd: np.ndarray, T_world_first: np.ndarray, resumed: TrialState) -> bool:
        """Close the gripper on the handle again (the hand is there); False if nothing is held. The part kept still
        while the hand was off it, so ``T_world_first`` (4, 4) -- the first grasp frame where the part was left --
        gives the new grasp's offset from the first one; the trial resumes in state ``resumed``."""
        if not self.robot.close_gripper():
            return False
        self._T_ee_first = screw.inverse_transform(self._read_pose()) @ T_world_first
        self._q_grasp = q_cmd.copy()
        self._regrasps_total += 1
        self.state = resumed
        return True

    def _hold(self, q_cmd: np.ndarray) -> None:
        """Hold the part open, the arm where it is, until request_close() (request_stop() ends the trial)."""
        resumed, self.state = self.state, TrialState.HOLD
        self.robot.command_joints(q_cmd)
        while not self._close_requested:
            self._step()
            self._held += self.robot.dt
        self.state = resumed

    def _read_joints(self) -> np.ndarray:
        """(7,) [rad] a joint reading; one that did not arrive (NaN) is waited for, a control period at a time,
        for up to max_dropped_time (then the trial fails with SENSOR_LOST)."""
        return self._read(self.robot.read_joints, "_last_joints")

    def _read_pose(self) -> np.ndarray:
        """(4, 4) the hand pose from a joint reading, waited for like :meth:`_read_joints`."""
        return self._read(self.robot.read_T_world_ee, "_last_pose")

    def _read(self, read: Callable[[], np.ndarray], last: str) -> np.ndarray:
        waited = 0.0
        while True:
            value = read()
            if np.all(np.isfinite(value)):
                setattr(self, last, value)
                return value
            self._dropped += 1
            if waited >= self.config.max_dropped_time:
                raise _TrialEndedError(Failure.SENSOR_LOST, "the joints")
            self._step()
            waited += self.robot.dt

    def _latest_joints(self) -> np.ndarray | None:
        """(7,) [rad] the latest joint reading that arrived, without waiting (to halt the arm where it is); None if
        none ever did."""
        q = self.robot.read_joints()
        if np.all(np.isfinite(q)):
            self._last_joints = q
        return self._last_joints

    def _T_world_first(self) -> np.ndarray:
        """(4, 4) where the first grasp frame is now: the hand pose mapped through the re-grasps' offset."""
        return self._read_pose() @ self._T_ee_first

    def _return_to(self, q_cmd: np.ndarray, T_world_target: np.ndarray, duration: float = 0.4) -> np.ndarray:
        """Bring the commanded hand back to a pose (the grasp pose after a blocked pull) and let it settle."""
        T_start = self.kin.T_world_ee(q_cmd)
        delta = screw.log(T_world_target @ screw.inverse_transform(T_start))  # world-frame twist to the target
        self.ik.start_motion(q_cmd)
        n = max(1, int(round(duration / self.robot.dt)))
        for i in range(1, n + int(round(0.2 / self.robot.dt)) + 1):
            a = min(1.0, i / n)
            target = screw.exp(delta, a) @ T_start
            q_dot, _ = self.ik.step(q_cmd, target)
            q_cmd = q_cmd + q_dot * self.robot.dt
            self.robot.command_joints(q_cmd, q_dot)
            self._step()
        return q_cmd

    def _retreat(self, q_cmd: np.ndarray) -> str:
        """Back the open hand away along its approach axis; the part is already released, so a retreat the arm
        cannot make ends the trial where it is instead of failing it. Returns a note for the outcome."""
        T_now = self._read_pose()
        try:
            move_to_pose(self.robot, self.ik, q_cmd, pre_grasp_pose(T_now, self.config.approach_distance), 0.5, 0.2)
        except MotionError as err:
            return f"; no retreat ({err})"
        return ""

    def _relax(self) -> None:
        """Hold the arm where it is (no force builds up) and let go."""
        q = self._latest_joints()
        if q is not None:
            self.robot.command_joints(q)
        self.robot.open_gripper()
        self.robot.step()

    # ------------------------------------------------------------------------------------------------ helpers
    def _add_force_factor(self, force: np.ndarray, contact_world: np.ndarray) -> ArticulationEstimate:
        """A pull's whole reaction ``force`` (3,) [N] world as a one-sided force factor at ``contact_world`` (3,) [m];
        returns the re-solved estimate."""
        self.estimator.add_force(force, contact_point_world=contact_world, one_sided=True)
        self._force_factors += 1
        return self._solve(float(np.linalg.norm(force)))

    def _opened(self, estimate: ArticulationEstimate) -> float:
        """[rad or m] how far the hand is along ``estimate`` from the grasp."""
        return self._theta_along(estimate, self._last_pose @ self._T_ee_first)

    def _early_stop(self, estimate: ArticulationEstimate) -> float:
        return self.config.early_stop[0] if estimate.joint_type == "revolute" else self.config.early_stop[1]

    def _range(self, estimate: ArticulationEstimate) -> float:
        return self.config.revolute_range if estimate.joint_type == "revolute" else self.config.prismatic_range

    @staticmethod
    def _theta_along(estimate: ArticulationEstimate, T_world_ee: np.ndarray) -> float:
        """[rad or m] configuration of the hand pose along the estimated screw (least squares on the log)."""
        log_B_A = screw.log(screw.inverse_transform(estimate.T_world_base) @ T_world_ee)
        return screw.project_theta(log_B_A, estimate.twist)

    def _preview(self) -> None:
        """Before the arm moves: what vision alone predicts, solved at the planned grasp frame, for observers (the
        operator sees the predicted joint at once). The trial's own estimator starts at the real grasp pose."""
        estimator = EstimatorJournal(self.T_world_grasp, self.config.estimator, self._record, "preview")
        estimator.add_affordance(self.prior.points_world, self.prior.flow_world, self.prior.std_world,
                                 self.prior.rival_flows_world)  # fmt: skip
        self._solve(0.0, estimator)

    def _solve(self, force: float, estimator: EstimatorJournal | None = None) -> ArticulationEstimate:
        estimator = estimator if estimator is not None else self.estimator
        start = time.perf_counter()
        estimate = estimator.solve(t=self._now)
        solve_ms = 1e3 * (time.perf_counter() - start)
        record = StepRecord(
            time=self._now,
            state=self.state,
            twist=estimate.twist.copy(),
            twist_std=estimate.twist_std.copy(),
            joint_type=estimate.joint_type,
            axis_direction_world=estimate.axis_direction_world.copy(),
            axis_point_world=estimate.axis_point_world.copy(),
            theta=float(estimate.theta[-1]) if len(estimate.theta) else 0.0,
            force=force,
            force_factors=self._force_factors,
            kinematic_measurements=estimator.num_kinematic,
            solve_ms=solve_ms,
            T_world_base=estimate.T_world_base.copy(),
            twist_covariance=estimate.twist_covariance.copy(),
            band_covariance=estimate.band_covariance.copy(),
        )
        self.log.append(record)
        if self.observer is not None:
            self.observer(record)
        return estimate

    def _step(self) -> None:
        self.robot.step()
        self._tick()

    def _tick(self) -> None:
        """After every control step of every phase: Stop, the timeout, and the force limit (a phase that does not
        read the wrist force itself -- the approach, a return, a re-grasp's moves, the hold -- has it read here)."""
        self._now += self.robot.dt
        if self._stop_requested:
            raise _TrialEndedError(Failure.STOPPED)
        if self._now - self._held > self.config.timeout:
            raise _TrialEndedError(Failure.TIMEOUT)
        if self._now - self._wrench_time > 1.5 * self.robot.dt:
            self._read_wrench()

    def _finish(self, failure: Failure, estimate=None, time_to_open=None, opened_theta=None, detail: str = ""):
        self.state = TrialState.FAILED
        reason = failure.value + (f": {detail}" if detail else "")
        return TrialResult(
            TrialState.FAILED, reason, failure, estimate, self.log, self._force_factors, self._max_force, self._now,
            time_to_open, opened_theta, self._regrasps_total, self._slips, self._dropped,
        )  # fmt: skip


def _prismatic_guide(estimate: ArticulationEstimate, direction_world: np.ndarray) -> ArticulationEstimate | None:
    """A pull along ``direction_world`` (3,) unit from the grasp, as an estimate the admittance loop can follow (a
    prismatic twist in the estimate's frame B); None when that is the estimate's own motion at the grasp."""
    R_world_B = estimate.T_world_base[:3, :3]
    v = estimate.twist[:3]
    if np.linalg.norm(v) > 1e-9 and float(R_world_B @ v @ direction_world) / np.linalg.norm(v) > 1.0 - 1e-9:
        return None
    twist = np.r_[R_world_B.T @ direction_world, 0.0, 0.0, 0.0]
    return replace(estimate, twist=twist, joint_type="prismatic", axis_direction_world=np.asarray(direction_world),
                   axis_point_world=estimate.T_world_base[:3, 3].copy())  # fmt: skip
