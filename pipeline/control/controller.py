"""One trial of shared-autonomy opening (paper sections "Implementation" and "Shared-autonomy Robot Experiments"):
approach the clicked grasp point, grasp, pull along the current estimate, learn from force and kinematics online,
open to the limit, close again.

States (:data:`pipeline.control.states.TRANSITIONS`; the controller refuses a change of state not listed)::

    APPROACH -> GRASP: at the grasp pose
    GRASP    -> PULL: the fingers hold the handle
    PULL     -> REGRASP: the arm can follow a revolute part no further, or the fingers slipped
    REGRASP  -> PULL: holding the handle again, turned about the axis
    PULL     -> HOLD: opened, when configured to hold open
    HOLD     -> CLOSE: request_close()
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

The controller is a dispatcher over that table: one handler per state returns a typed :class:`Transition`, and a
:class:`TrialContext` carries what passes between states (the grasp's offset, the force factors, the pull's limits
lowered by slips, the re-grasp a state planned). PULL and CLOSE share one motion handler: an admittance motion
(:meth:`OpeningController._admittance`) that ends on an event (:mod:`pipeline.control.events`) as an
:class:`~pipeline.control.states.Outcome`. Stop, the timeout, the force trip and lost sensors are checked at every
control step by :class:`pipeline.control.guard.GuardedRobot` and end the trial from wherever it is.

Opening, a blocked pull before the part moved (the whole wrist force held near the threshold) becomes a one-sided
force factor; the hand returns to the grasp pose and pulls along the re-solved estimate -- or, if that is within
``explore_cone`` of a pull already refused, along the likeliest direction the estimate's covariance still allows
(:mod:`pipeline.control.explore`), until the part moves (bounded tries). Once moving, a kinematic measurement every
2 mm / 0.5 deg re-solves the estimate the pull follows; a stop soon after the start is a force factor too
(``early_stop``); a slip or, on a revolute part, the workspace edge leads to REGRASP; the configured range, the
joint's stop (no progress at the threshold) or the workspace edge ends the opening. Any state may end in FAILED with
a :class:`~pipeline.control.states.Failure`: no motion after the allowed force factors, IK infeasible, force limit,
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
wrong sign (docs/architecture.md, the sliding door).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from pipeline import screw
from pipeline.control.admittance import admittance_command
from pipeline.control.effort import EffortConfig, PullEffort, part_size
from pipeline.control.events import (
    BlockedDetector,
    Event,
    Sample,
    SlipDetector,
    StallDetector,
    WorkspaceEdgeDetector,
)
from pipeline.control.explore import next_pull_direction
from pipeline.control.guard import GuardedRobot, TrialEndedError
from pipeline.control.motion import (
    ArmKinematics,
    DifferentialIK,
    IKConfig,
    MotionError,
    move_to_pose,
    plan_regrasp,
    pose_error,
    pre_grasp_pose,
    return_to_pose,
)
from pipeline.control.probe import probe_grasp
from pipeline.control.stance import WORKING_POSTURE, StanceConfig, choose_stance, park
from pipeline.control.states import Failure, Outcome, TrialState, allowed
from pipeline.estimation.estimator import ArticulationEstimate, EstimatorConfig
from pipeline.estimation.journal import EstimatorJournal, Sink
from pipeline.perception.prior import AffordancePrior
from pipeline.robot_interface import RobotInterface

__all__ = [
    "ControllerConfig",
    "Failure",
    "OpeningController",
    "Outcome",
    "StepRecord",
    "TrialContext",
    "TrialResult",
    "TrialState",
    "Transition",
]

log = logging.getLogger("ajar.controller")
MOBILE_LIMIT_APPROACH = 10.0
"""[1/s] on the mobile base the controller's IK slows each joint into its limit margin (IKConfig.limit_approach)."""
MOBILE_LIMIT_SLOW_ZONE = 0.25
"""[rad or m] on the mobile base the hand slows as an arm joint moving toward a limit comes within this of its margin
(to a fifth at the margin): the base has time to take over, and a part that the arm cannot follow further is let go
(re-grasped) at the workspace edge's crawl instead of the wrist force spiking as the joint stops dead (a dishwasher
door at 80 %: 56 N). The fixed robot keeps the figures it was measured with."""


@dataclass(frozen=True)
class ControllerConfig:
    """Trial settings. Speeds and forces are of the grasp point."""

    approach_distance: float = 0.1
    """[m] pre-grasp stand-off along the approach axis."""
    approach_time: float = 1.0
    """[s] per approach segment (pre-grasp, grasp)."""
    working_posture: tuple[float, ...] | None = WORKING_POSTURE
    """[rad] the approach's IK starts from (and its redundancy rests at) this posture -- the iiwa's elbow up, hand
    forward -- rather than wherever the arm waits (raised out of the camera's view); None: where it waits."""
    opening_speed: float = 0.06
    """[m/s] speed of the grasp point along the estimated motion."""
    closing_speed: float = 0.1
    """[m/s] same, closing."""
    revolute_range: float = math.radians(170)
    """[rad] the configured range of a revolute joint: opening stops here if no joint limit stops it first."""
    prismatic_range: float = 0.7
    """[m] the same for a prismatic joint (outside drawers slide out 0.55-0.7 m: nearly their depth)."""
    pull_force: float = 10.0
    """[N] resistance along the estimated motion below which the pull goes at full speed (with ``effort`` None;
    the schedule sets its own)."""
    force_threshold: float = 20.0
    """[N] resistance at which the pull stops advancing (and backs off above it): held here without motion
    means blocked (before the part moved) or the joint limit (after). With ``effort`` the threshold is adapted
    while opening (pipeline.control.effort) and this is only the joint-pinned edge's force."""
    effort: EffortConfig | None = field(default_factory=EffortConfig)
    """How the threshold, the speed and the admittances adapt to the part (pipeline.control.effort, docs/force.md):
    gentle first, ramping to break a catch, then following the resistance measured; None: the paper's fixed
    pull_force and force_threshold (the default before issue 36; ``--fixed`` in the opening benches)."""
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
    regrasp_rotations: tuple[float, ...] = tuple(math.radians(a) for a in (-75.0, -60.0, -30.0, 0.0, 30.0, 60.0, 75.0))
    """[rad] grasp rotations about the joint axis, from the first grasp, a re-grasp chooses from. A hand on a bar
    turns about it until its palm (9 cm across, sim.world.gripper_visual) meets the front: at 75 deg its edge comes
    2.9 cm toward the front, inside the 3.5-3.8 cm a dishwasher's handle stands proud (the click measures it); at
    90 deg, 4.5 cm. A door hinged near the floor needs the turn: held from under at -60 deg the wrist met the floor
    at 88-89 % (scene-synthesizer dishwashers); at -75 deg the hand is nearly level under the opened door (92 %).
    At -90 deg an oven door closing again brought the arm's three roll joints into line, hand pointing down, and the
    admittance chattered at 12 Hz (46 N). The simulated grasp is a drive and the fingers do not collide: a finger
    between the bar and the front is assumed to fit, as it already was at 60 deg."""
    regrasp_min_gain: float = math.radians(5)
    """[rad] a re-grasp must let the arm follow the estimate at least this much further."""
    regrasp_back_off: tuple[float, ...] = (0.0, math.radians(6), math.radians(12))
    """[rad] if no re-grasp can be planned where the arm stopped, bring the part back by each of these (total)
    and plan again: at the very edge of its workspace the arm may not be able to back its hand off the handle."""
    regrasp_back_off_speed: float = 0.1
    """[rad/s] how fast the part is brought back (a minimum-jerk move; at 0.3 rad/s a 0.7 m dishwasher door's hand
    moved at up to 0.4 m/s and the wrist force spiked to 51 N)."""
    regrasp_settle: float = 0.5
    """[s] after bringing the part back, the arm holds still up to this long (until the hand moves less than
    stall_distance per stall_time) before the re-grasp is planned and the fingers let go: a part let go while it
    still rebounds from the back-off drifts away from where the plan expects it (a dishwasher door, undamped, went
    on 0.17 rad while the hand came round)."""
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
    stance: StanceConfig = field(default_factory=StanceConfig)
    """Where a mobile base parks before the approach (pipeline.control.stance; a fixed base ignores it)."""
    park_base: bool = True
    """A mobile base parks at a stance chosen from the vision-only estimate before the approach; False: the arm
    reaches from where the base waits."""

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

    def range_for(self, joint_type: str) -> float:
        """[rad or m] the configured range of a joint of this type (revolute_range, prismatic_range)."""
        return self.revolute_range if joint_type == "revolute" else self.prismatic_range

    def early_stop_for(self, joint_type: str) -> float:
        """[rad or m] early_stop for a joint of this type."""
        return self.early_stop[0] if joint_type == "revolute" else self.early_stop[1]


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
    force_threshold: float = float("nan")
    """[N] the pull's threshold as then adapted (pipeline.control.effort), or the fixed one."""
    compliance_scale: float = float("nan")
    """The factor then on the across-motion admittance (pipeline.control.effort; 0.5: twice as stiff as the
    configured ControllerConfig.compliance, 2: half as stiff)."""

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


@dataclass(frozen=True)
class Transition:
    """What a state's handler returns: the next state (the dispatcher checks it against the transition table), and
    for FAILED the Failure and its detail."""

    to: TrialState
    failure: Failure | None = None
    detail: str = ""
    relax: bool = True
    """FAILED: relax the arm and let go (Stop halts it instead, keeping the grasp)."""

    @staticmethod
    def failed(failure: Failure, detail: str = "", relax: bool = True) -> Transition:
        return Transition(TrialState.FAILED, failure, detail, relax)


@dataclass
class TrialContext:
    """What passes between the states of one trial: the handlers read and write it, nothing else does."""

    q_cmd: np.ndarray | None = None
    """(dof,) [rad, m] the commanded joints."""
    T_world_base: np.ndarray | None = None
    """(4, 4) B: where the hand was once it first held the handle (the kinematics are relative to it)."""
    estimate: ArticulationEstimate | None = None
    """The latest estimate (None before the first solve at the grasp)."""
    guide: ArticulationEstimate | None = None
    """After a blocked pull: a pull along another direction, followed until the part moves (a solve)."""
    ended: Outcome | None = None
    """How the motion a re-grasp interrupted ends without moving again (it slipped twice at one place)."""
    resume: TrialState | None = None
    """The motion (PULL or CLOSE) a re-grasp returns to."""
    slip_target: tuple[np.ndarray, bool] | None = None
    """REGRASP after a slip: (the first grasp frame where the part was left (4, 4), slipped there before)."""
    plan: tuple | None = None
    """REGRASP at the workspace edge: (the plan (pipeline.control.motion.plan_regrasp), the hand pose it was made at
    (4, 4), the first grasp frame there (4, 4))."""
    opening: Outcome | None = None
    """How the opening ended (the reason a successful trial gives)."""
    t_grasped: float = 0.0
    """[s] robot time of the first solve at the grasp."""
    time_to_open: float | None = None
    opened_theta: float | None = None
    # the grasp
    T_ee_first: np.ndarray = field(default_factory=lambda: np.eye(4))
    """(4, 4) the first grasp frame seen from the hand (identity until a re-grasp)."""
    rotation: float = 0.0
    """[rad] the held grasp's rotation about the joint axis from the first grasp."""
    q_grasp: np.ndarray | None = None
    """(dof,) [rad, m] the posture at the held grasp: where the redundant arm returns when closing."""
    q_first_grasp: np.ndarray | None = None
    regrasps: int = 0
    """Re-grasps at the workspace edge in this direction (opening, closing)."""
    regrasps_total: int = 0
    moved: bool = False
    """The part has moved since the grasp."""
    # what the part taught
    force_factors: int = 0
    measured: list = field(default_factory=list)
    """Per kinematic measurement: (t [s], |F| [N], T_world_first (4, 4))."""
    blocked_directions: list = field(default_factory=list)
    """(3,) world: the pulls the part did not follow."""
    # the pull's limits, lowered by slips
    force_threshold: float = 0.0
    """[N] the fixed threshold, or with an effort schedule its cap (the ceiling, lowered by slips)."""
    part_size: float | None = None
    """[m] the clicked part's front as the camera saw it (pipeline.control.effort.part_size; None without a
    prior's points)."""
    need: float | None = None
    """[N] the resistance the part was last measured to need while moving (pipeline.control.effort)."""
    pull_force: float = 0.0
    slip_speed: float = 1.0
    slips: int = 0
    slip_pose: np.ndarray | None = None
    """(4, 4) where the last slip left the part (the first grasp frame)."""


@dataclass(frozen=True)
class _MotionEnd:
    """How one admittance motion ended (:meth:`OpeningController._admittance`), with what the motion learned."""

    outcome: Outcome | Failure
    q_cmd: np.ndarray
    """(dof,) [rad, m] the commanded joints where it ended."""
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


class OpeningController:
    """Runs one trial on ``robot``. ``T_world_grasp`` (4, 4) is the grasp frame at the clicked handle (tool z along
    the approach); ``prior`` the vision's affordance prediction, or None for kinematics and force alone.
    ``observer(record)`` is called after every estimate update, ``on_state(state)`` after every change of state.
    ``recorder(event, **fields)`` (an episode's
    :meth:`pipeline.recording.episode.EpisodeWriter.write`) gets every estimator input and solve, the state changes and
    the result as they happen; hand it a :class:`pipeline.recording.episode.RecordingRobot` as ``robot`` to record the
    robot's measurements and commands too.

    The trial is a dispatcher over the transition table: one handler per state (:meth:`_approach`, :meth:`_grasp`,
    :meth:`_move` for PULL and CLOSE, :meth:`_regrasp`, :meth:`_hold`, :meth:`_release`) takes the
    :class:`TrialContext` and returns a :class:`Transition`."""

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
        on_state: Callable[[TrialState], None] | None = None,
    ) -> None:
        self.robot, self.kin = robot, kinematics
        self._on_state = on_state
        self.T_world_grasp = screw.check_rigid_transform(T_world_grasp, "T_world_grasp")
        self.prior = prior
        self.config = c = config if config is not None else ControllerConfig()
        self.observer = observer
        self._record: Sink = recorder if recorder is not None else (lambda event, **fields: None)
        mobile = kinematics.base_dof > 0
        self.ik = DifferentialIK(kinematics, IKConfig(limit_approach=MOBILE_LIMIT_APPROACH if mobile else None))
        """The motion's IK: on a mobile robot, base and arm together (whole-body)."""
        self._slow_zone = MOBILE_LIMIT_SLOW_ZONE if mobile else None
        self._reach_ik = DifferentialIK(kinematics, IKConfig(move_base=False, limit_approach=MOBILE_LIMIT_APPROACH)) \
            if mobile else self.ik  # fmt: skip
        """Point-to-point moves of the hand (approach, re-grasps, retreat): the arm alone, the base where it is."""
        self._plan_ik = DifferentialIK(kinematics, IKConfig(dt=1 / 30, move_base=False))  # lookahead, not control
        self.guard = GuardedRobot(robot, max_dropped_time=c.max_dropped_time, trip_force=c.force_trip * c.max_force,
                                  timeout=c.timeout)  # fmt: skip
        self.estimator: EstimatorJournal | None = None
        self.log: list[StepRecord] = []
        cap = c.force_threshold if c.effort is None else c.effort.ceiling * c.force_trip * c.max_force
        self.context = TrialContext(force_threshold=cap, pull_force=c.pull_force)
        self.effort_now: tuple[float, float] = (cap, 1.0)
        """The pull's threshold [N] and the factor on the across-motion admittance, as last set."""
        self._close_requested = False
        self._state = None
        self.state = TrialState.APPROACH

    @property
    def state(self) -> TrialState:
        return self._state

    @state.setter
    def state(self, value: TrialState) -> None:
        if value != self._state:
            if self._state is not None and not allowed(self._state, value):
                raise RuntimeError(f"the controller went {self._state.name} -> {value.name}, which is not in "
                                   "pipeline.control.states.TRANSITIONS: a bug in the controller")  # fmt: skip
            self._record("state", t=self.guard.now, state=value)
            self._state = value
            if self._on_state is not None:
                self._on_state(value)

    def request_stop(self) -> None:
        """End the trial at the next control step, from any thread: the arm halts and holds where it is (keeping
        its grasp, if any); the trial fails with Failure.STOPPED."""
        self.guard.stop_requested = True

    def request_close(self) -> None:
        """From any thread: end the opening where it is now (or the HOLD) and close the part. Ignored before the
        part is grasped or once closing."""
        self._close_requested = True

    # ------------------------------------------------------------------------------------------------ run
    def run(self) -> TrialResult:
        """Run the trial to its end (SUCCEEDED or FAILED) and return what happened: each state's handler in turn,
        the transition table checking every change. Whatever goes wrong inside -- a solver error, a recorder that
        cannot write -- the arm relaxes and lets go before the error goes on."""
        handlers = {TrialState.APPROACH: self._approach, TrialState.GRASP: self._grasp, TrialState.PULL: self._move,
                    TrialState.CLOSE: self._move, TrialState.REGRASP: self._regrasp, TrialState.HOLD: self._hold,
                    TrialState.RELEASE: self._release}  # fmt: skip
        ctx, transition = self.context, Transition(TrialState.APPROACH)
        try:
            while self.state not in (TrialState.SUCCEEDED, TrialState.FAILED):
                try:
                    transition = handlers[self.state](ctx)
                except (MotionError, TrialEndedError) as err:
                    failure = err.failure if isinstance(err, TrialEndedError) else Failure.IK_INFEASIBLE
                    transition = Transition.failed(failure, str(err) if isinstance(err, MotionError) else err.detail)
                if transition.failure is Failure.STOPPED:  # halt here; the grasp (if any) holds
                    self.guard.halt()
                elif transition.failure is not None and transition.relax:
                    self.guard.relax()
                self.state = transition.to
        except BaseException:
            try:
                self.guard.relax()
            except Exception:  # noqa: BLE001 -- the first error is the one to report
                log.exception("relaxing the arm after an error failed too")
            raise
        result = _result(self.state, transition, ctx, self.guard, self.log)
        self._record("result", t=self.guard.now, state=result.state, reason=result.reason, failure=result.failure,
                     force_factors=result.force_factors, max_force=result.max_force, duration=result.duration,
                     time_to_open=result.time_to_open, opened_theta=result.opened_theta,
                     regrasps=result.regrasps)  # fmt: skip
        return result

    # ------------------------------------------------------------------------------------------------ handlers
    def _approach(self, ctx: TrialContext) -> Transition:
        """APPROACH: the vision-only estimate at the planned grasp for observers (the operator sees the predicted
        joint at once; the trial's own estimator starts at the real grasp pose), then pre-grasp and grasp poses."""
        c, guard = self.config, self.guard
        preview = None
        if self.prior is not None:
            journal = EstimatorJournal(self.T_world_grasp, c.estimator, self._record, "preview")
            journal.add_affordance(self.prior.points_world, self.prior.flow_world, self.prior.std_world,
                                   self.prior.rival_flows_world)  # fmt: skip
            preview = self._solve(ctx, 0.0, journal)
        q_cmd = guard.read_joints()
        pre = pre_grasp_pose(self.T_world_grasp, c.approach_distance)
        posture = None if c.working_posture is None else np.asarray(c.working_posture, dtype=np.float64)
        if self.kin.base_dof > 0 and c.park_base:  # a mobile base parks from the vision-only estimate (without one:
            if preview is not None:  # a pull straight back from the front), the arm taking its working posture
                twist = screw.adjoint(preview.T_world_base) @ preview.twist
                twist /= np.linalg.norm(twist[3:] if preview.joint_type == "revolute" else twist[:3])
                expected = c.range_for(preview.joint_type)
            else:
                twist, expected = np.r_[-self.T_world_grasp[:3, 2], 0.0, 0.0, 0.0], c.range_for("prismatic")
            points = None if self.prior is None else self.prior.points_world
            arm = q_cmd[self.kin.base_dof :] if posture is None else posture
            stance = choose_stance(self.kin, q_cmd, self.T_world_grasp, twist, expected, points, c.stance, arm)
            self._record("stance", t=guard.now, q_base=stance.q_base, reach=stance.reach, clear=stance.clear,
                         candidates=stance.candidates, posture=stance.posture)  # fmt: skip
            log.info("%s", stance.describe())
            posture = stance.posture
            q_cmd = park(self.robot, self.kin, q_cmd, stance.q_base, posture, on_step=guard.tick)
        if self.kin.base_dof > 0 and posture is not None:
            posture = self.kin.with_arm(q_cmd, posture)
        q_cmd = move_to_pose(
            self.robot, self._reach_ik, q_cmd, pre, c.approach_time, on_step=guard.tick, q_start=posture
        )
        ctx.q_cmd = move_to_pose(
            self.robot, self._reach_ik, q_cmd, self.T_world_grasp, c.approach_time, on_step=guard.tick
        )
        return Transition(TrialState.GRASP)

    def _grasp(self, ctx: TrialContext) -> Transition:
        """GRASP: close the fingers; B is where the hand really is once it holds the handle."""
        if not self.robot.close_gripper():
            return Transition.failed(Failure.GRASP_FAILED, relax=False)
        ctx.T_world_base = self.guard.read_pose()
        ctx.q_grasp, ctx.q_first_grasp = ctx.q_cmd.copy(), ctx.q_cmd.copy()
        self.estimator = EstimatorJournal(ctx.T_world_base, self.config.estimator, self._record, "trial")
        if self.prior is not None:
            self.estimator.add_affordance(self.prior.points_world, self.prior.flow_world, self.prior.std_world,
                                          self.prior.rival_flows_world)  # fmt: skip
            ctx.part_size = part_size(self.prior.points_world)
        return Transition(TrialState.PULL)

    def _move(self, ctx: TrialContext) -> Transition:
        """PULL and CLOSE, the one motion handler: an admittance motion along the estimate (opening, or back to the
        grasp pose closing), and where its end leads -- a slip or, on a revolute part, the workspace edge to
        REGRASP; opening, a blocked pull or an early stop to a force factor and another pull; else the motion's
        end."""
        closing = self.state is TrialState.CLOSE
        if ctx.estimate is None:  # the first solve at the grasp
            ctx.t_grasped = self.guard.now
            ctx.estimate = self._solve(ctx, 0.0)
        ended, ctx.ended = ctx.ended, None
        if ended is not None:  # a re-grasp found it goes no further
            return self._motion_ended(ctx, ended, closing)
        end = self._admittance(ctx, ctx.guide if ctx.guide is not None else ctx.estimate, closing)
        ctx.q_cmd = end.q_cmd
        if end.estimate is not ctx.guide:  # solved meanwhile: the estimate leads again
            ctx.estimate, ctx.guide = end.estimate, None
        if end.outcome is Outcome.SLIP:
            return self._recover_slip(ctx, end.slip)
        if end.outcome is Outcome.WORKSPACE:
            if self._plan_regrasp(ctx, closing):
                return Transition(TrialState.REGRASP)
        elif not closing and (explored := self._explore(ctx, end)) is not None:
            return explored
        return self._motion_ended(ctx, end.outcome, closing)

    def _regrasp(self, ctx: TrialContext) -> Transition:
        """REGRASP: take hold of the handle again -- after a slip where the part was left, or at the workspace edge
        turned about the axis as planned -- and return to the motion (PULL or CLOSE)."""
        c, resume = self.config, ctx.resume
        if ctx.slip_target is not None:
            (T_first_kept, again), ctx.slip_target = ctx.slip_target, None
            T_now = self.guard.read_pose()
            T_target = T_first_kept @ screw.inverse_transform(ctx.T_ee_first)  # the held grasp, on the part as it is
            # back off the handle and come in again along the approach axis; at the edge of the workspace (a drawer
            # pulled out to its stop) the arm may manage neither way-point: then straight to the grasp
            for waypoint in (pre_grasp_pose(T_now, c.slip_retreat), pre_grasp_pose(T_target, c.slip_retreat)):
                try:
                    ctx.q_cmd = move_to_pose(self.robot, self._reach_ik, ctx.q_cmd, waypoint, c.approach_time / 2,
                                             on_step=self.guard.tick)  # fmt: skip
                except MotionError:  # raised before the arm moves: it stays where it is
                    continue
            ctx.q_cmd = move_to_pose(
                self.robot, self._reach_ik, ctx.q_cmd, T_target, c.approach_time, on_step=self.guard.tick
            )
            if not self._take_hold(ctx, T_first_kept):
                return self._motion_ended(ctx, Failure.REGRASP_FAILED, resume is TrialState.CLOSE)
            if again:  # slipped twice at one place: closing, it closes no further; opening, after moving, the limit
                ctx.ended = Outcome.CLOSED if resume is TrialState.CLOSE else (Outcome.LIMIT_SLIPPED if ctx.moved
                                                                                else None)  # fmt: skip
            return Transition(resume)
        (plan, T_now, T_first), ctx.plan = ctx.plan, None
        self.robot.open_gripper()
        T_new, retreat = plan.T_world_grasp, pre_grasp_pose(T_now, plan.retreat)
        q_cmd = move_to_pose(self.robot, self._reach_ik, ctx.q_cmd, retreat, c.approach_time, on_step=self.guard.tick)
        q_cmd = move_to_pose(self.robot, self._reach_ik, q_cmd, pre_grasp_pose(T_new, plan.approach), c.approach_time,
                             on_step=self.guard.tick, q_start=plan.q_rest)  # fmt: skip
        ctx.q_cmd = move_to_pose(self.robot, self._reach_ik, q_cmd, T_new, c.approach_time, on_step=self.guard.tick)
        if not self._take_hold(ctx, T_first):
            return self._motion_ended(ctx, Failure.REGRASP_FAILED, resume is TrialState.CLOSE)
        ctx.rotation = plan.rotation
        ctx.regrasps += 1
        return Transition(resume)

    def _hold(self, ctx: TrialContext) -> Transition:
        """HOLD: hold the part open, the arm where it is, until request_close() (request_stop() ends the trial)."""
        self.robot.command_joints(ctx.q_cmd)
        while not self._close_requested:
            self.guard.step()
            self.guard.held += self.robot.dt
        ctx.regrasps = 0
        return Transition(TrialState.CLOSE)

    def _release(self, ctx: TrialContext) -> Transition:
        """RELEASE: open the fingers and back the hand away along its approach axis; the part is already released,
        so a retreat the arm cannot make ends the trial where it is instead of failing it."""
        self.robot.open_gripper()
        T_now = self.guard.read_pose()
        try:
            move_to_pose(self.robot, self._reach_ik, ctx.q_cmd, pre_grasp_pose(T_now, self.config.approach_distance),
                         0.5, 0.2, on_step=self.guard.tick)  # fmt: skip
        except MotionError as err:
            return Transition(TrialState.SUCCEEDED, detail=f"; no retreat ({err})")
        except TrialEndedError as err:  # Stop, the force limit or the timeout: the arm halts where it is
            self.guard.halt()
            return Transition(TrialState.SUCCEEDED, detail=f"; the retreat ended early ({err})")
        return Transition(TrialState.SUCCEEDED)

    # ------------------------------------------------------------------------------------------------ the motion
    def _admittance(self, ctx: TrialContext, estimate: ArticulationEstimate, closing: bool) -> _MotionEnd:
        """Move along ``estimate`` (opening, or back toward theta = 0 when ``closing``) under admittance control
        (:func:`pipeline.control.admittance.admittance_command`) until an event ends the motion. Returns how it
        ended (an Outcome or Failure.NO_MOTION, with what it learned)."""
        c, dt, guard = self.config, self.robot.dt, self.guard
        sign = -1.0 if closing else 1.0
        speed = ctx.slip_speed * (c.closing_speed if closing else c.opening_speed)
        p_base = ctx.T_world_base[:3, 3]
        T_cmd = self.kin.T_world_ee(ctx.q_cmd)
        T_last_measured = guard.read_pose() @ ctx.T_ee_first
        q_cmd, moving, speed_scale, dropped_for = ctx.q_cmd, closing or ctx.moved, 1.0, 0.0
        effort, compliance, rot_compliance, blocked_at = _pull_effort(c, ctx, estimate, T_last_measured[:3, 3], closing,
                                                                      guard.now, self._record)  # fmt: skip
        threshold, pull_force, turn = ctx.force_threshold, ctx.pull_force, 1.0
        watch = _Watchers(c, ctx, self.kin, self.ik, guard.now, T_last_measured[:3, 3], blocked_at)
        held_probes, strongest, direction = 0, np.zeros(3), np.zeros(3)  # the largest force, the last pull direction
        self.ik.start_motion(ctx.q_grasp)
        while True:
            if self._close_requested and not closing:
                return _MotionEnd(Outcome.CLOSE_REQUESTED, q_cmd, estimate)
            wrench = guard.read_wrench()
            force, force_norm = wrench[:3], float(np.linalg.norm(wrench[:3]))
            strongest = force.copy() if force_norm > np.linalg.norm(strongest) else strongest
            T_now, fresh, dropped_for = guard.read_hand(dropped_for)
            p_now = T_now[:3, 3]
            # a slip? Then a probe across the estimated motion tells a free hand from a held part
            if (event := watch.slip.update(Sample(guard.now, dt, force, p_now, moving))) is not None:
                free, resisted, q_cmd = probe_grasp(guard, self.ik, q_cmd, T_cmd, estimate, distance=c.probe_distance,
                                                    duration=c.probe_time, force=c.probe_force)  # fmt: skip
                self._record("probe", t=guard.now, resisted=resisted, free=free)
                if free:
                    return _MotionEnd(Outcome.SLIP, q_cmd, estimate, slip=event)
                watch.slip.held(guard.now, event)
                watch.stall.restart(guard.now, T_now[:3, 3])
                held_probes += 1
                if not moving and held_probes >= c.max_held_probes:  # the force swings at a part giving nowhere
                    return _MotionEnd(Outcome.BLOCKED, q_cmd, estimate, force=strongest, direction=direction)
                continue
            T_first = T_now @ ctx.T_ee_first  # the first grasp frame, where the part has carried it
            if moving and fresh:  # a kinematic measurement every measure_distance / measure_angle, then re-solve
                if (measured := self._measure(ctx, T_last_measured, T_first, force_norm)) is not None:
                    T_last_measured, estimate = T_first, measured
            elif np.linalg.norm(T_first[:3, 3] - p_base) > c.moved_distance:
                moving = ctx.moved = True
            xi_world = screw.adjoint(estimate.T_world_base) @ estimate.twist  # the motion at the hand, per unit theta
            v_hand = screw.velocity_at(xi_world, p_now)
            v_norm = float(np.linalg.norm(v_hand))
            if v_norm < 1e-6:  # the hand sits on the estimated axis: nothing to follow
                return _MotionEnd(Failure.NO_MOTION, q_cmd, estimate)
            if not closing and theta_along(estimate, T_first) >= c.range_for(estimate.joint_type):
                return _MotionEnd(Outcome.RANGE, q_cmd, estimate)
            if closing and np.linalg.norm(T_first[:3, 3] - p_base) < c.closed_distance:
                return _MotionEnd(Outcome.CLOSED, q_cmd, estimate)
            direction, speed_now = sign * v_hand / v_norm, speed_scale * speed  # toward opening (or closing)
            if effort is not None:  # the threshold adapted; a stop once the part opened past an early stop ends it
                now = effort.step(guard.now, dt, p_now, force, direction, speed_now, moving, estimate)  # fmt: skip
                threshold, pull_force, speed_now, turn = now.threshold, now.pull_force, now.speed, now.turn
                ctx.need, self.effort_now = effort.need(ctx.need), (threshold, effort.compliance_scale)
                if now.stopped and theta_along(estimate, T_first) >= c.early_stop_for(estimate.joint_type):  # opening
                    return _MotionEnd(Outcome.LIMIT, q_cmd, estimate, force=force)
            command = admittance_command(
                direction, v_norm, sign * turn * xi_world[3:], wrench, speed=speed_now,
                threshold=threshold, pull_force=pull_force, compliance=compliance, rot_compliance=rot_compliance,
            )  # fmt: skip
            sample = Sample(guard.now, dt, force, p_now, moving, resistance=command.resistance)
            if (event := watch.blocked.update(sample)) is not None:
                return _MotionEnd(Outcome.BLOCKED, q_cmd, estimate, force=event.force, direction=direction)
            if (event := watch.stall.update(sample)) is not None:  # pulled against: the part's limit; else the arm
                outcome = Outcome.CLOSED if closing else (Outcome.LIMIT if event.resisted else Outcome.WORKSPACE)
                return _MotionEnd(outcome, q_cmd, estimate, force=None if closing else force)
            q_cmd, q_dot, speed_scale, tracking = _follow_command(self.ik, self.kin, q_cmd, T_cmd, command, dt,
                                                                  speed_scale, c.max_joint_speed,
                                                                  self._slow_zone)  # fmt: skip
            sample = replace(sample, speed_scale=speed_scale, q_cmd=q_cmd, tracking_error=tracking)
            if (event := watch.edge.update(sample)) is not None:
                self._record("workspace_edge", t=guard.now, detail=event.detail)
                return _MotionEnd(Outcome.WORKSPACE, q_cmd, estimate)
            self.robot.command_joints(q_cmd, q_dot)
            guard.step()

    def _measure(self, ctx: TrialContext, T_last: np.ndarray, T_first: np.ndarray, force: float):
        """A kinematic measurement of the first grasp frame ``T_first`` (4, 4) once it moved measure_distance or
        turned measure_angle from ``T_last``, and the re-solved estimate (None: not yet)."""
        c = self.config
        rotation = np.linalg.norm(pose_error(T_last, T_first)[3:])
        moved = np.linalg.norm(T_first[:3, 3] - T_last[:3, 3])
        if moved < c.measure_distance and rotation < c.measure_angle:
            return None
        self.estimator.add_kinematic(T_first)
        ctx.measured.append((self.guard.now, force, T_first))
        return self._solve(ctx, force)

    def _explore(self, ctx: TrialContext, end: _MotionEnd) -> Transition | None:
        """Opening, a pull the part did not follow: a stop soon after the start (the pull, not the joint, is wrong)
        or a blocked pull becomes a one-sided force factor (the pull's whole reaction force, "the part cannot move
        along -F"), and the next pull is the likeliest one not yet refused (:mod:`pipeline.control.explore`). None:
        the motion's end is not such a pull."""
        c = self.config

        def learn(contact_world: np.ndarray) -> ArticulationEstimate:
            self.estimator.add_force(end.force, contact_point_world=contact_world, one_sided=True)
            ctx.force_factors += 1
            return self._solve(ctx, float(np.linalg.norm(end.force)))

        opened = theta_along(ctx.estimate, self.guard.last_pose @ ctx.T_ee_first)  # [rad or m] from the grasp
        if end.outcome is Outcome.LIMIT and opened < c.early_stop_for(ctx.estimate.joint_type):
            if ctx.force_factors < c.max_force_factors:  # learn where the hand is, and pull on
                self._record("early_stop", t=self.guard.now, opened=opened)
                ctx.estimate = learn((self.guard.last_pose @ ctx.T_ee_first)[:3, 3])
                return Transition(TrialState.PULL)
        if end.outcome is not Outcome.BLOCKED:
            return None
        if ctx.force_factors >= c.max_force_factors:
            return self._motion_ended(ctx, Failure.NO_MOTION, closing=False)
        ctx.blocked_directions.append(end.direction)
        ctx.estimate = learn(ctx.T_world_base[:3, 3])
        ctx.q_cmd = return_to_pose(self.robot, self.ik, self.kin, ctx.q_cmd, ctx.T_world_base, on_step=self.guard.tick)
        direction = next_pull_direction(ctx.estimate, ctx.blocked_directions, c.explore_cone)
        if direction is None:
            return self._motion_ended(ctx, Failure.NO_MOTION, closing=False)
        ctx.guide = _prismatic_guide(ctx.estimate, direction)
        self._record("explore", t=self.guard.now, direction=direction, follows_estimate=ctx.guide is None)
        return Transition(TrialState.PULL)

    def _motion_ended(self, ctx: TrialContext, ended: Outcome | Failure, closing: bool) -> Transition:
        """Where the end of the opening (or closing) motion leads: opening, to HOLD, CLOSE or RELEASE; closing,
        to RELEASE; a Failure that ends either, to FAILED (closing, only a slip or a failed re-grasp does: the part
        is open as it should be, and the hand lets go)."""
        c = self.config
        if closing:
            if ended in (Failure.SLIPPED, Failure.REGRASP_FAILED):
                return Transition.failed(ended)
            return Transition(TrialState.RELEASE)
        ctx.guide = None  # closing follows the estimate, not a pull that explored
        ctx.time_to_open = self.guard.now - ctx.t_grasped
        ctx.opened_theta = theta_along(ctx.estimate, self.guard.read_pose() @ ctx.T_ee_first)
        if isinstance(ended, Failure):
            return Transition.failed(ended)
        ctx.opening = ended
        if c.hold_open and not self._close_requested:
            return Transition(TrialState.HOLD)
        if c.close_after_opening or self._close_requested:
            ctx.regrasps = 0
            return Transition(TrialState.CLOSE)
        return Transition(TrialState.RELEASE)

    # ------------------------------------------------------------------------------------------------ re-grasping
    def _recover_slip(self, ctx: TrialContext, slip: Event) -> Transition:
        """The fingers came off the handle (:meth:`_admittance` returned Outcome.SLIP). The kinematic measurements
        since the force reached its pre-slip level are the hand sliding, not the part moving: the estimator is
        rebuilt without them. The part is where the last measurement before them put it; REGRASP takes hold of the
        handle there, and from now on the pull stops advancing below the force the grip gave way at. Too many
        slips fail the trial with SLIPPED."""
        c = self.config
        ctx.slips += 1
        peak, t_peak = slip.peak, slip.t_peak
        keep = len(ctx.measured)
        while keep > 0 and ctx.measured[keep - 1][0] > t_peak:  # after the fall: the hand came free
            keep -= 1
        while keep > 0 and ctx.measured[keep - 1][1] >= 0.8 * peak:  # at the peak: the fingers were sliding
            keep -= 1
        T_first_kept = ctx.measured[keep - 1][2] if keep > 0 else ctx.T_world_base
        self._record("slip", t=self.guard.now, peak_force=peak, dropped_measurements=len(ctx.measured) - keep,
                     T_world_first=T_first_kept, slips=ctx.slips)  # fmt: skip
        self.robot.open_gripper()  # whatever the fingers still touch, let go before moving
        # slipping again where the last slip left the part: it stops there (its limit, or it is stuck)
        again = ctx.slip_pose is not None and np.linalg.norm(T_first_kept[:3, 3] - ctx.slip_pose[:3, 3]) < 0.01
        ctx.slip_pose = T_first_kept
        closing = self.state is TrialState.CLOSE
        if ctx.slips > c.max_slips and not again:
            ctx.estimate = self._solve(ctx, peak)
            return self._motion_ended(ctx, Failure.SLIPPED, closing)
        self.estimator.rollback(keep, t=self.guard.now)
        del ctx.measured[keep:]
        ctx.moved = keep > 0
        ctx.estimate = self._solve(ctx, peak)
        ctx.force_threshold = c.slip_force_margin * min(ctx.force_threshold, peak)
        ctx.pull_force = min(ctx.pull_force, 0.5 * ctx.force_threshold)
        ctx.slip_speed *= c.slip_slow_down
        ctx.resume, ctx.slip_target = self.state, (T_first_kept, again)
        return Transition(TrialState.REGRASP)

    def _plan_regrasp(self, ctx: TrialContext, closing: bool) -> bool:
        """At the edge of the workspace on a revolute part: plan the grasp, turned about the estimated axis, from
        which the arm can follow the estimate furthest (into ``ctx.plan`` for REGRASP). False if no re-grasp helps
        or none is left."""
        c, estimate = self.config, ctx.estimate
        if ctx.regrasps >= c.max_regrasps or estimate.joint_type != "revolute":
            return False
        xi_world = screw.adjoint(estimate.T_world_base) @ estimate.twist
        xi_world = (-1.0 if closing else 1.0) * xi_world / np.linalg.norm(xi_world[3:])
        backed_off = 0.0
        for back_off in c.regrasp_back_off:
            if back_off > backed_off:  # at the very edge the hand may not even let go: bring the part back first
                target = screw.exp(-xi_world, back_off - backed_off) @ self.guard.read_pose()
                duration = (back_off - backed_off) / c.regrasp_back_off_speed
                ctx.q_cmd = return_to_pose(self.robot, self.ik, self.kin, ctx.q_cmd, target, duration=duration,
                                           on_step=self.guard.tick)  # fmt: skip
                backed_off = back_off
                _settle(self.robot, self.guard, ctx.q_cmd, c.regrasp_settle, c.stall_time, c.stall_distance)
            T_now = self.guard.read_pose()
            T_first = T_now @ ctx.T_ee_first
            theta_now = theta_along(estimate, T_first)
            to_go = theta_now if closing else c.range_for(estimate.joint_type) - theta_now
            plan = plan_regrasp(
                self._plan_ik, self.guard.read_joints(), T_now, xi_world, to_go, ctx.rotation, c.regrasp_rotations,
                speed=0.3, approach_distance=c.approach_distance, q_rests=(ctx.q_first_grasp,),
            )  # fmt: skip
            if plan is not None and plan.reach >= back_off + c.regrasp_min_gain:
                ctx.plan, ctx.resume = (plan, T_now, T_first), self.state
                return True
        return False

    def _take_hold(self, ctx: TrialContext, T_world_first: np.ndarray) -> bool:
        """Close the gripper on the handle again (the hand is there); False if nothing is held. The part kept still
        while the hand was off it, so ``T_world_first`` (4, 4) -- the first grasp frame where the part was left --
        gives the new grasp's offset from the first one."""
        if not self.robot.close_gripper():
            return False
        ctx.T_ee_first = screw.inverse_transform(self.guard.read_pose()) @ T_world_first
        ctx.q_grasp = ctx.q_cmd.copy()
        ctx.regrasps_total += 1
        return True

    # ------------------------------------------------------------------------------------------------ estimates
    def _solve(self, ctx: TrialContext, force: float, estimator: EstimatorJournal | None = None):
        estimator = estimator if estimator is not None else self.estimator
        start = time.perf_counter()
        estimate = estimator.solve(t=self.guard.now)
        record = StepRecord(
            time=self.guard.now, state=self.state, twist=estimate.twist.copy(), twist_std=estimate.twist_std.copy(),
            joint_type=estimate.joint_type, axis_direction_world=estimate.axis_direction_world.copy(),
            axis_point_world=estimate.axis_point_world.copy(),
            theta=float(estimate.theta[-1]) if len(estimate.theta) else 0.0, force=force,
            force_factors=ctx.force_factors, kinematic_measurements=estimator.num_kinematic,
            solve_ms=1e3 * (time.perf_counter() - start), T_world_base=estimate.T_world_base.copy(),
            twist_covariance=estimate.twist_covariance.copy(), band_covariance=estimate.band_covariance.copy(),
            force_threshold=self.effort_now[0], compliance_scale=self.effort_now[1],
        )  # fmt: skip
        self.log.append(record)
        if self.observer is not None:
            self.observer(record)
        return estimate


def _pull_effort(c: ControllerConfig, ctx: TrialContext, estimate: ArticulationEstimate, p_hand: np.ndarray,
                 closing: bool, now: float, record: Sink) -> tuple[PullEffort | None, float, float, float]:  # fmt: skip
    """One motion's adapted effort (pipeline.control.effort), recorded, and what it sets: (the effort or None without
    ControllerConfig.effort, the admittance across the motion [m/s per N] and in rotation [rad/s per N m], the
    threshold [N] a blocked-pull detector is given)."""
    if c.effort is None:
        return None, c.compliance, c.rot_compliance, ctx.force_threshold
    effort = PullEffort(c.effort, estimate, p_hand, cap=ctx.force_threshold, need=ctx.need, closing=closing,
                        refused=ctx.force_factors, compliance=c.compliance, rot_compliance=c.rot_compliance,
                        size=ctx.part_size)  # fmt: skip
    schedule = effort.schedule
    record("effort", t=now, spread_deg=math.degrees(effort.spread), tight=schedule.tight, ramp_to=schedule.ramp_to,
           threshold=schedule.threshold, compliance=effort.compliance, part_size=ctx.part_size,
           speed_share=effort.speed_share)  # fmt: skip
    return effort, effort.compliance, effort.rot_compliance, effort.blocked_at(c.blocked_fraction)


class _Watchers:
    """The event detectors (:mod:`pipeline.control.events`) one admittance motion watches."""

    def __init__(self, c: ControllerConfig, ctx: TrialContext, kin: ArmKinematics, ik: DifferentialIK, now: float,
                 p_start: np.ndarray, blocked_at: float) -> None:  # fmt: skip
        """``blocked_at`` [N]: the threshold a pull held without motion is blocked at (the effort schedule's ramp
        end, or the fixed threshold)."""
        self.slip = SlipDetector(now, window=c.slip_window, min_force=c.slip_min_force, drop=c.slip_drop,
                                 holdoff=c.probe_holdoff)  # fmt: skip
        self.blocked = BlockedDetector(threshold=blocked_at, fraction=c.blocked_fraction,
                                       time=c.blocked_time, hold=c.blocked_hold, spike=c.blocked_spike)  # fmt: skip
        resisted = ctx.pull_force if c.effort is None else min(ctx.pull_force, 0.6 * c.effort.floor)
        self.stall = StallDetector(now, p_start, time=c.stall_time, distance=c.stall_distance,
                                   pull_force=resisted)  # fmt: skip
        arm = np.arange(kin.dof) >= kin.base_dof  # a base joint at its limit is no workspace edge: the arm may go on
        self.edge = WorkspaceEdgeDetector(
            np.where(arm, kin.lower, -np.inf), np.where(arm, kin.upper, np.inf), margin=ik.config.limit_margin + 0.005,
            min_speed_scale=c.min_speed_scale,
            pinned_time=c.pinned_time, threshold=min(c.force_threshold, ctx.force_threshold),
            max_tracking_error=c.max_tracking_error,
        )  # fmt: skip


def _follow_command(ik: DifferentialIK, kin: ArmKinematics, q_cmd: np.ndarray, T_cmd: np.ndarray, command, dt: float,
                    speed_scale: float, max_joint_speed: float, slow_zone: float | None = None):  # fmt: skip
    """Advance the commanded hand pose ``T_cmd`` (4, 4, updated in place) by the admittance ``command`` over ``dt``
    and follow it by differential IK. Near a wrist singularity a slow hand needs fast joints, which lag and shake
    the grasp: the speed scale drops so that no joint goes faster than ``max_joint_speed`` [rad/s]. With
    ``slow_zone`` [rad] it also drops, to a fifth, as an arm joint moving toward a limit nears the IK's margin.
    Returns (q_cmd (dof,), q_dot (dof,), the new speed scale, the IK's tracking error [m])."""
    v_cmd, omega_cmd = command.velocity, command.angular_velocity
    T_cmd[:3, 3] += v_cmd * dt
    T_cmd[:3, :3] = screw.exp(np.r_[0.0, 0.0, 0.0, omega_cmd], dt)[:3, :3] @ T_cmd[:3, :3]
    q_dot, _ = ik.step(q_cmd, T_cmd, np.concatenate([v_cmd, omega_cmd]))
    q_cmd = q_cmd + q_dot * dt
    joint_speed = float(np.abs(q_dot[kin.base_dof :]).max())  # the arm's: a base's speeds are limited by the QP
    limit_scale = 1.0
    if slow_zone is not None:
        arm, margin = slice(kin.base_dof, None), ik.config.limit_margin
        room = np.where(q_dot[arm] > 0, kin.upper[arm] - margin - q_cmd[arm], q_cmd[arm] - kin.lower[arm] - margin)
        moving = np.abs(q_dot[arm]) > 1e-3
        if np.any(moving):
            limit_scale = float(np.clip(np.min(room[moving]) / slow_zone, 0.2, 1.0))
    speed_scale = min(limit_scale, max_joint_speed / max(joint_speed, 1e-9), speed_scale * 1.05)
    tracking = float(np.linalg.norm(kin.T_world_ee(q_cmd)[:3, 3] - T_cmd[:3, 3]))
    return q_cmd, q_dot, speed_scale, tracking


def _settle(robot, guard: GuardedRobot, q_cmd: np.ndarray, duration: float, window_s: float, still: float) -> None:
    """Hold the arm at ``q_cmd`` (dof,) for up to ``duration`` [s], less once the hand has come to rest: it moved less
    than a quarter of ``still`` [m] over the last ``window_s`` [s] (ControllerConfig.stall_time, stall_distance)."""
    window = max(1, int(round(window_s / robot.dt)))
    positions = [guard.read_pose()[:3, 3]]
    for _ in range(int(round(duration / robot.dt))):
        robot.command_joints(q_cmd)
        guard.step()
        positions.append(guard.read_pose()[:3, 3])
        if len(positions) > window // 2 and np.ptp(np.asarray(positions[-window:]), axis=0).max() < still / 4:
            return


def theta_along(estimate: ArticulationEstimate, T_world_ee: np.ndarray) -> float:
    """[rad or m] configuration of a hand pose (4, 4) along the estimated screw (least squares on the log)."""
    log_B_A = screw.log(screw.inverse_transform(estimate.T_world_base) @ T_world_ee)
    return screw.project_theta(log_B_A, estimate.twist)


def _result(state: TrialState, last: Transition, ctx: TrialContext, guard: GuardedRobot, log_: list) -> TrialResult:
    """The trial's result once the dispatcher reached SUCCEEDED or FAILED by ``last``."""
    if state is TrialState.SUCCEEDED:
        reason, failure = ctx.opening.value + last.detail, None
    else:
        reason, failure = last.failure.value + (f": {last.detail}" if last.detail else ""), last.failure
    return TrialResult(state, reason, failure, ctx.estimate, log_, ctx.force_factors, guard.max_force, guard.now,
                       ctx.time_to_open, ctx.opened_theta, ctx.regrasps_total, ctx.slips, guard.dropped)  # fmt: skip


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
