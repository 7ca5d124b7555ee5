"""Trials in simulation: :class:`TrialRunner` is the one path from a click to a scored, recorded trial -- click ->
mask and prior (pipeline.perception.click) -> grasp frame -> controller -> score against the ground truth, recorded
as an episode -- used by the cell (sim.cell: clicks from the browser) and by :func:`run_trial`, the headless
trial of ``app.cli open``, the benchmarks and the controller's tests. Scoring, like recording and the app's
streaming, wraps the robot the controller drives (pipeline.robot_interface.RobotDecorator).

The headless click is emulated as a point on the handle (varied by the seed), as an operator would click; the camera
sees it at a pixel, and the click segmenter (pipeline.perception.segment) finds the part's pixels from there, as in
the app. The simulator's own mask is an ablation (TrialConfig.segmenter = "ground_truth").
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from pipeline import screw
from pipeline.control.controller import (
    ControllerConfig,
    Failure,
    OpeningController,
    StepRecord,
    TrialResult,
    TrialState,
)
from pipeline.control.mobile_base import MobileBaseConfig
from pipeline.control.motion import ArmKinematics, grasp_frame
from pipeline.perception.click import ClickConfig, ClickedPart
from pipeline.perception.prior import DEFAULT_PRIOR, AffordancePrior, check_prior_name
from pipeline.perception.segment import DEFAULT_SEGMENTER, SegmentationError, check_segmenter_name
from pipeline.recording.camera import CameraRecordConfig
from pipeline.recording.episode import EpisodeWriter, RecordingRobot, check_free_space, new_episode_path
from pipeline.robot_interface import RobotDecorator, RobotInterface, pixel_point
from sim import articulated, objects
from sim.camera import CameraRecorder, CameraRecordingRobot
from sim.faults import FaultConfig
from sim.perception import GroundTruth, Perception
from sim.placement import Placement, mobile_layout, reachable_placement
from sim.segmentation import click_pixel, part_mask, robot_mask
from sim.world import Q_READY, TOOL_OFFSET, World, WorldConfig

BaseKind = Literal["fixed", "mobile"]
BASE_KINDS = ("fixed", "mobile")
"""The robots a trial can run: the iiwa on a pedestal, or on a mobile base (pipeline.control.mobile_base)."""


def check_base_kind(name: str, where: str) -> None:
    if name not in BASE_KINDS:
        raise ValueError(f"{where}: the base is one of {BASE_KINDS}, not {name!r}")


@dataclass(frozen=True)
class TrialConfig:
    """One headless trial."""

    encoder_noise: float = 2e-4
    """[rad] std of the joint encoders."""
    wrench_noise: float = 0.3
    """[N] (and N m) std of each wrist wrench component."""
    prior_points: int = 500
    """The visual prior is subsampled to at most this many points."""
    click_margin: float = 0.01
    """[m] emulated clicks land at least this far inside the ends of a bar handle."""
    place_robot: bool | None = None
    """Stand the robot where it can reach the whole motion (sim.placement); None: for procedural objects, not for
    the ambiguous cabinet, which keeps the world's default layout."""
    prior: str = DEFAULT_PRIOR
    """The visual prior by name (pipeline.perception.prior.PRIORS): "network" (the default: pipeline.perception.flow)
    or "heuristic" (drawer-like pull along the front's normal); for the benches also "adversarial" (sim.adversarial:
    the truth made deliberately wrong, confidently)."""
    segmenter: str = DEFAULT_SEGMENTER
    """The click segmenter by name (pipeline.perception.segment.SEGMENTERS; DEFAULT_SEGMENTER by default), or
    "ground_truth" (the simulator's mask, for ablations)."""
    controller: ControllerConfig = ControllerConfig()
    runs_dir: Path | None = None
    """Record the trial as an episode file here (pipeline.recording.episode); None: not recorded."""
    camera: CameraRecordConfig | None = CameraRecordConfig()
    """What of the camera a recorded trial keeps (JPEG frames at the app's stream rate, depth once a second:
    pipeline.recording.camera); None: no camera in the episode (rendering it costs about 0.5 s of CPU per second
    of robot time on this 2-core machine)."""
    faults: FaultConfig = FaultConfig()
    """Faults the world injects (sim.faults)."""
    weights: Path | None = None
    """The flow network's weights for the "network" prior (None: the committed pipeline/perception/weights/flow.pt)."""
    base: BaseKind = "fixed"
    """The robot: "fixed" (the iiwa on a pedestal, stood where it reaches the whole motion: sim.placement, with the
    true joint) or "mobile" (on an omnidirectional base with a lift, waiting MOBILE_DISTANCE from the handle; it
    parks from the vision's estimate and moves with the arm: pipeline.control.stance). The app, ``app.cli open`` and
    the opening benches default to "mobile" and say so; a trial built here without one stays the paper's setting,
    as the tests written for it expect."""

    def __post_init__(self) -> None:
        check_base_kind(self.base, "TrialConfig.base")
        check_prior_name(self.prior, "TrialConfig.prior")
        check_segmenter_name(self.segmenter, "TrialConfig.segmenter")
        if not (self.encoder_noise >= 0 and self.wrench_noise >= 0 and self.prior_points >= 1):
            raise ValueError("TrialConfig: the noise levels must be >= 0 and prior_points >= 1")


SUCCESS_FRACTION = 0.9
"""A trial succeeds when its controller succeeded and the part opened at least this fraction of its range (the
FlowBot3D / ManiSkill criterion)."""
SUCCESS_RULE = "success = the controller succeeded and the part opened >= 90 % of its range (a failure never counts)"
"""The rule in words, for the benches' tables."""


@dataclass(frozen=True)
class TrialOutcome:
    """A trial's result with the ground truth beside it: the one scored result of a trial, headless or from the app.

    It scores honestly: a trial whose controller failed is not a success, whatever the joint's final value (the
    approach can knock a door open; a force trip can come after the part opened). Such a trial is
    :attr:`opened_despite_failure`, reported beside the failures, never counted with the successes."""

    object_name: str
    part_name: str
    part_index: int | None
    """The part scored, or None: the click selected a part the world does not know (nothing scored)."""
    seed: int
    result: TrialResult
    opened_fraction: float
    """Largest true joint position reached over the joint's range (nan when no part was scored)."""
    closed_to: float
    """[rad or m] true joint position at the end."""
    true_joint_type: screw.JointType | None
    joint_type_correct: bool
    axis_error_deg: float
    """Angle between the estimated and true axis (revolute) or direction (prismatic) [deg]; nan without one."""
    click_iou: float = float("nan")
    """IoU of the clicked part's mask (the click segmenter's) with the simulator's mask; nan if the click was
    refused, 1 with the ground-truth segmenter."""
    true_twist_B: np.ndarray | None = None
    """(6,) the part's true twist (v, omega) in the trial's grasp frame B, normalised as the estimator's (|omega| = 1
    revolute, |v| = 1 prismatic), opening positive; None without an estimate."""
    bands: dict[str, Band | None] = field(default_factory=dict)
    """The estimate's calibrated 3-sigma band (StepRecord.band_std) against the truth at each of
    :data:`BAND_STAGES` (None: the trial never got there)."""
    marginal_bands: dict[str, Band | None] = field(default_factory=dict)
    """The same with the factor graph's own marginal (StepRecord.twist_std), to show what the calibration adds."""
    wall_s: float = float("nan")
    """[s] wall time from the click to the trial's end (the app's trials; nan headless)."""
    base_travel: float = 0.0
    """[m] how far a mobile base's footprint centre travelled over the floor during the trial (0 for a fixed base)."""

    @property
    def opened(self) -> bool:
        """The part opened at least SUCCESS_FRACTION of its range (whatever the controller said)."""
        return bool(self.opened_fraction >= SUCCESS_FRACTION)

    @property
    def success(self) -> bool:
        """The controller succeeded and the part opened at least SUCCESS_FRACTION of its range."""
        return self.result.state is TrialState.SUCCEEDED and self.opened

    @property
    def opened_despite_failure(self) -> bool:
        """The part opened far enough but the controller failed: counted as a failure, reported beside it."""
        return self.opened and self.result.state is not TrialState.SUCCEEDED

    def opened_text(self, digits: int = 0) -> str:
        """'opened 93 % of its range' (with 'despite the failure' when so), or 'not scored'."""
        if math.isnan(self.opened_fraction):
            return "not scored"
        despite = " despite the failure" if self.opened_despite_failure else ""
        return f"opened {100 * self.opened_fraction:.{digits}f} % of its range{despite}"

    def describe(self) -> str:
        """One line for a person: the verdict, what ended the trial and how far the part opened (the app's message,
        the CLI's)."""
        r = self.result
        verdict = "success" if self.success else "failed"
        return f"{self.part_name}: {verdict} -- {r.state.value} ({r.reason}); {self.opened_text(1)}"

    @classmethod
    def unscored(cls, object_name: str, seed: int, result: TrialResult, wall_s: float = float("nan")) -> TrialOutcome:
        """A trial on a part the world does not know (the click's grasp point on no part): nothing to score."""
        return cls(object_name, "?", None, seed, result, float("nan"), float("nan"), None, False, float("nan"),
                   wall_s=wall_s)  # fmt: skip


@dataclass(frozen=True)
class Band:
    """One estimate's 3-sigma band checked against the true twist."""

    covered: bool
    """Every component of the true twist lies within the estimate's +-3 sigma."""
    halfwidth: float
    """[1] the band's largest half-width, 3 sigma of the widest component (a band made wide to cover shows here)."""
    z: float
    """The largest error over std among the components (inf where a component the estimate fixes is wrong): the
    band covers at k sigma when z <= k, so how much wider it had to be shows too."""


BAND_STAGES = ("prior", "1deg", "end")
"""Where a trial's band is checked: the vision-only estimate (before the arm pulls), the first estimate after 1 deg
or 5 mm of motion along the estimate (its own theta), and the last estimate."""
FIRST_MOTION = {"revolute": np.radians(1.0), "prismatic": 0.005}
"""[rad or m] the motion along the estimate after which the "1deg" band is read."""


def band_of(record: StepRecord, true_twist_B: np.ndarray, k: float = 3.0, marginal: bool = False) -> Band:
    """Whether ``record``'s twist lies within ``k`` sigma of ``true_twist_B`` (6,) in every component, and how wide
    its band is: the calibrated band, or with ``marginal`` the graph's marginal. A component the std leaves at 0
    (omega = 0 in a prismatic marginal) covers only an equal truth."""
    error = np.abs(np.asarray(record.twist) - true_twist_B)
    std = np.asarray(record.twist_std if marginal else record.band_std)
    covered = bool(np.all(error <= k * std + 1e-9))
    z = np.where(std > 0, error / np.where(std > 0, std, 1.0), np.where(error <= 1e-9, 0.0, np.inf))
    return Band(covered, float(k * np.max(std)), float(np.max(z)))


def bands(log: list[StepRecord], true_twist_B: np.ndarray, marginal: bool = False) -> dict[str, Band | None]:
    """The band (see band_of) at each of :data:`BAND_STAGES` over a trial's estimate ``log``."""
    if not log:
        return {stage: None for stage in BAND_STAGES}
    moved = next((r for r in log if r.kinematic_measurements > 0 and abs(r.theta) >= FIRST_MOTION[r.joint_type]),
                 None)  # fmt: skip
    records = {"prior": log[0], "1deg": moved, "end": log[-1]}
    return {stage: None if r is None else band_of(r, true_twist_B, marginal=marginal) for stage, r in records.items()}


def emulated_click(world: World, index: int, rng: np.random.Generator, margin: float = 0.01) -> np.ndarray:
    """(3,) [m] a world point where a person would click to grasp part ``index`` (sim.articulated.Part.grasp_O and
    click_points_O): on a named handle, along its longest side uniformly within ``margin`` of its ends, on its
    front; else near the grasp point on the part's outward face. Closed-part coordinates: call it on a closed
    part."""
    part = world.model.parts[index]
    span = part.click_span_O(margin)
    if span is not None:
        points, along, (lo, hi) = span
        point_O = points[np.argmin(np.abs(along - rng.uniform(lo, hi)))]
    else:
        points = part.click_points_O
        point_O = points[rng.integers(min(len(points), 40))]  # within a few cm of the grasp point
    return (world.config.T_world_object @ np.r_[point_O, 1.0])[:3]


def visible(
    frame, part_px: np.ndarray, robot_px: np.ndarray, point_world: np.ndarray, tolerance: float = 0.015
) -> bool:
    """Whether the camera sees the part whose pixels are ``part_px`` (H, W) bool at a world point (3,): the pixel
    it projects to shows that part at that depth, and none of its 8 neighbours is the robot (``robot_px``)
    (simulation ground truth; the emulated operator clicks what is on the screen, not a pixel at the edge of the
    arm's silhouette)."""
    u, v = click_pixel(frame, point_world)
    h, w = frame.depth.shape
    ui, vi = int(round(u)), int(round(v))  # the pixel the segmenter takes the click at (pipeline.perception.segment)
    if not (1 <= ui < w - 1 and 1 <= vi < h - 1):
        return False
    if not part_px[vi, ui] or robot_px[vi - 1 : vi + 2, ui - 1 : ui + 2].any():
        return False  # not the part, or at the edge of the arm's silhouette (the segmenter refuses robot pixels)
    depth_point = (screw.inverse_transform(frame.T_world_camera) @ np.r_[point_world, 1.0])[2]
    return abs(float(frame.depth[vi, ui]) - depth_point) <= tolerance


def visible_click(world: World, frame, index: int, rng: np.random.Generator, margin: float = 0.01) -> np.ndarray:
    """:func:`emulated_click` where the camera sees it: the seeded click if visible, else the nearest visible one
    of the part's click points, else -- the grasp site hidden (a desk's sliding door seen edge-on, the arm before
    the handle) -- the visible pixel of the part nearest the grasp site on the image, at least 3 px inside the
    part's outline: where a person would point at the part they see. Raises SegmentationError only when the camera
    sees no such pixel of the part."""
    click = emulated_click(world, index, rng, margin)
    part_px, robot_px = part_mask(world, frame, index), robot_mask(world, frame)
    if visible(frame, part_px, robot_px, click):
        return click
    T = world.config.T_world_object
    candidates = world.model.parts[index].click_points_O @ T[:3, :3].T + T[:3, 3]
    for point in candidates[np.argsort(np.linalg.norm(candidates - click, axis=1))]:
        if visible(frame, part_px, robot_px, point):
            return point
    inner = cv2.erode(part_px.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    inner &= (np.asarray(frame.depth) > 0) & ~(cv2.dilate(robot_px.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
    rows, cols = np.nonzero(inner)
    if len(rows):
        u, v = click_pixel(frame, click)
        nearest = int(np.argmin((cols - u) ** 2 + (rows - v) ** 2)) if np.isfinite(u + v) else 0
        return pixel_point(frame, int(cols[nearest]), int(rows[nearest]))
    raise SegmentationError(f"the camera does not see part {world.model.parts[index].name!r}")


WAIT_POSTURES = (Q_READY, Q_READY + [0.9, 0, 0, 0, 0, 0, 0], Q_READY + [-0.9, 0, 0, 0, 0, 0, 0])
"""[rad] where the arm waits for the click: raised (the camera sees every door of the cabinet), else swung to one
side or the other -- what an operator does when the raised hand hides the handle on the screen."""


def click_in_view(world: World, index: int, rng: np.random.Generator, margin: float = 0.01):
    """(camera frame, click (3,) [m]) of :func:`visible_click`, with the arm waiting in the first of WAIT_POSTURES
    from which the camera sees part ``index``'s grasp; SegmentationError when it is hidden from all of them."""
    seed_state = rng.bit_generator.state
    for posture in WAIT_POSTURES:
        world.set_robot_posture(posture)
        frame = world.read_camera()
        rng.bit_generator.state = seed_state  # the same seeded click whichever posture shows it
        try:
            return frame, visible_click(world, frame, index, rng, margin)
        except SegmentationError as err:
            hidden = err
    raise hidden


def camera_prior(
    world: World,
    index: int,
    rng: np.random.Generator,
    click_world: np.ndarray,
    max_points: int = 500,
    segmenter: str = DEFAULT_SEGMENTER,
    prior: str = DEFAULT_PRIOR,
    frame=None,
) -> tuple[AffordancePrior, np.ndarray, float]:
    """The visual prior ``prior`` (pipeline.perception.prior.PRIORS) on the part the click selects in one camera frame,
    as the app builds it (pipeline.perception.click.interpret_click). Returns (prior, the front's normal (3,) toward
    the robot, the clicked mask's IoU with the simulator's mask of part ``index``).

    The click is ``click_world`` (3,) [m] (say :func:`emulated_click`) at the pixel the camera sees it;
    ``segmenter`` names the click segmenter (pipeline.perception.segment.SEGMENTERS), or "ground_truth" for the
    simulator's mask (ablations); ``frame`` the camera frame already read (default: a new one). Raises
    SegmentationError when the segmenter refuses the click."""
    frame = world.read_camera() if frame is None else frame
    runner = TrialRunner(world, perception=Perception(ClickConfig(prior_points=max_points, prior=prior), segmenter))
    accepted = runner.accept(frame, click_pixel(frame, click_world), rng, part_index=index)
    return accepted.clicked.prior, accepted.clicked.normal_world, accepted.iou(part_mask(world, frame, index))


def build_world(
    model: articulated.ArticulatedModel,
    index: int,
    seed: int,
    *,
    encoder_noise: float,
    wrench_noise: float,
    faults: FaultConfig | None = None,
    place: bool = True,
    stance: Placement | None = None,
    base: BaseKind = "fixed",
) -> tuple[World, Placement | None]:
    """The one world builder (the cell's scenes and the headless trials): ``model`` with the sensors' noise seeded by
    ``seed``, and the robot stood where it reaches the whole motion of part ``index`` (``stance``, else searched for
    with ``place``: sim.placement; neither, the world's default layout). With ``base`` "mobile" the robot is the iiwa
    on its mobile base, waiting in front of part ``index`` (sim.placement.mobile_layout; the default layout's cabinet
    on the floor at the lift's lowest). Returns (world, the stance used or None)."""
    check_base_kind(base, "build_world")
    world_config = WorldConfig(encoder_noise=encoder_noise, wrench_noise=wrench_noise, seed=seed,
                               faults=faults if faults is not None else FaultConfig())  # fmt: skip
    if base == "mobile" and stance is None:
        if place:
            stance = mobile_layout(model, index)
        else:
            mobile = MobileBaseConfig()
            pedestal = mobile.lift_range[0]
            T = world_config.T_world_object.copy()
            T[2, 3] += world_config.pedestal - pedestal  # the object stays on the floor
            stance = Placement(T, pedestal, float("nan"), mobile)
    if place and stance is None:
        stance = reachable_placement(model, index, ArmKinematics(tool_offset=TOOL_OFFSET))
    if stance is not None:
        world_config = stance.world_config(world_config)
    return World(model, world_config), stance


def run_trial(
    model: articulated.ArticulatedModel | objects.ObjectSpec,
    index: int,
    seed: int,
    *,
    config: TrialConfig | None = None,
    observer=None,
    stance: Placement | None = None,
    click_uv: tuple[float, float] | None = None,
) -> TrialOutcome:
    """Click part ``index`` of ``model`` (seeded click point and sensor noise) and run one closed-loop trial.
    ``stance`` is a placement already searched for (sim.placement.reachable_placement); else one is searched for
    when the config asks to place the robot (in front of part ``index``). ``click_uv`` [px]: click this pixel of the
    camera image, the arm parked, instead of emulating a click on part ``index`` (the trial is scored on the part
    the click selects; a click on no known part is not scored). A click the segmenter refuses, or a part the camera
    does not show, ends the trial as Failure.CLICK_REFUSED with the reason, before the arm moves."""
    config = config if config is not None else TrialConfig()
    model = objects.model(model) if isinstance(model, objects.ObjectSpec) else model
    if not 0 <= index < len(model.parts):
        raise ValueError(f"{model.name} has parts 0..{len(model.parts) - 1}, not {index}")
    rng = np.random.default_rng(seed)
    place = config.place_robot if config.place_robot is not None else model.name != objects.CABINET_NAME
    world, stance = build_world(model, index, seed, encoder_noise=config.encoder_noise,
                                wrench_noise=config.wrench_noise, faults=config.faults, place=place,
                                stance=stance, base=config.base)  # fmt: skip
    click_world = None
    click = ClickConfig(prior_points=config.prior_points, prior=config.prior, weights=config.weights)
    perception = Perception(click, config.segmenter)
    runner = TrialRunner(world, runs_dir=config.runs_dir, observer=observer, perception=perception,
                         camera=config.camera)  # fmt: skip
    try:
        if click_uv is None:
            frame, click_world = click_in_view(world, index, rng, config.click_margin)
            click_uv = click_pixel(frame, click_world)
            accepted = runner.accept(frame, click_uv, rng, part_index=index, seed=seed)
        else:
            world.set_robot_posture(Q_READY)
            frame = world.read_camera()
            accepted = runner.accept(frame, click_uv, rng, seed=seed)
    except SegmentationError as err:
        return score(ScoringRobot(world), index, seed, refused(str(err)))
    if click_world is None:
        click_world, index = accepted.clicked.grasp_world, accepted.part_index
    start = EpisodeStart(model.name, None if index is None else model.parts[index].name, index, seed,
                         tuple(click_uv), click_world, accepted.T_world_grasp, config.controller, click,
                         config.segmenter, stance=stance, faults=config.faults)  # fmt: skip
    outcome = runner.run(accepted, config.controller, seed, start, part_index=index)
    return outcome if index is None else replace(outcome, click_iou=accepted.iou(part_mask(world, frame, index)))


def refused(reason: str) -> TrialResult:
    """The result of a trial that ended at the click (Failure.CLICK_REFUSED): nothing moved."""
    return TrialResult(state=TrialState.FAILED, reason=f"click refused: {reason}", failure=Failure.CLICK_REFUSED,
                       estimate=None, log=[], force_factors=0, max_force=0.0, duration=0.0, time_to_open=None,
                       opened_theta=None)  # fmt: skip


@dataclass(frozen=True)
class ClickAccepted:
    """A click that selected a part: the trial starts from it."""

    clicked: ClickedPart
    part_index: int | None
    """The part under the grasp point (simulation ground truth), or None."""
    T_world_grasp: np.ndarray
    """(4, 4) the grasp frame at the grasp point, the tool's z along the approach (into the part's front)."""

    def iou(self, truth: np.ndarray) -> float:
        """The clicked mask's intersection over union with a mask (H, W) bool (the simulator's, of a part)."""
        return float((self.clicked.mask & truth).sum() / max((self.clicked.mask | truth).sum(), 1))


class ScoringRobot(RobotDecorator):
    """The world as the controller drives it, remembering after every step the largest opening each part reached
    (ground truth for scoring). ``robot``: the world wrapped by others (the app's streaming), default the world."""

    def __init__(self, world: World, robot: RobotInterface | None = None) -> None:
        super().__init__(robot if robot is not None else world)
        self.world = world
        self.max_joint_positions = world.part_joint_positions()
        self.base_travel = 0.0
        """[m] the mobile base's path length on the floor so far (its true x and y joints: the footprint's centre)."""
        self._mobile = world.kinematics.base_dof > 0
        self._base_xy = np.asarray(world.robot.get_qpos(), dtype=np.float64)[:2]

    def step(self) -> None:
        super().step()
        self.max_joint_positions = np.maximum(self.max_joint_positions, self.world.part_joint_positions())
        if self._mobile:
            xy = np.asarray(self.world.robot.get_qpos(), dtype=np.float64)[:2]
            self.base_travel += float(np.linalg.norm(xy - self._base_xy))
            self._base_xy = xy


CAMERA_RECORD = CameraRecordConfig()
"""What of the camera a recorded trial keeps by default."""


class TrialRunner:
    """The one path from a click to a scored, recorded trial -- the app's cell and the headless trials alike:
    click -> mask and prior (``perception``, the services loaded once: sim.perception.Perception) -> grasp frame ->
    controller -> score against the world's ground truth, and with ``runs_dir`` record it as an episode.

    ``robot`` is what the controller drives (default the world; the cell passes the world wrapped so that every
    step streams and paces); ``observer(record)`` gets every estimate update, ``on_state(state)`` every change of
    the trial's state."""

    def __init__(self, world: World, *, robot: RobotInterface | None = None, runs_dir: Path | None = None,
                 observer: Callable[[StepRecord], None] | None = None,
                 perception: Perception | None = None,
                 on_state: Callable[[TrialState], None] | None = None,
                 camera: CameraRecordConfig | None = CAMERA_RECORD) -> None:  # fmt: skip
        self.world, self.robot = world, (robot if robot is not None else world)
        self.perception = perception if perception is not None else Perception()
        self.runs_dir, self.observer, self.on_state = runs_dir, observer, on_state
        self.camera = camera
        """What of the camera a recorded trial keeps (sim.camera.CameraRecorder); None: none (the app's cell
        writes its own stream's frames into the episode instead, :attr:`episode`)."""
        self.episode: EpisodeWriter | None = None
        """The episode being written while a recorded trial runs, else None."""

    def accept(self, frame, click_uv: tuple[float, float], rng: np.random.Generator, *, part_index: int | None = None,
               seed: int = 0) -> ClickAccepted:  # fmt: skip
        """Interpret a click at ``click_uv`` [px] in ``frame`` (SegmentationError with the reason if it selects no
        part): its mask, prior, grasp point and grasp frame, and the part it selected. ``part_index`` and ``seed``:
        the trial's, for the simulator's own segmenter and prior (sim.perception.GroundTruth)."""
        exclude = robot_mask(self.world, frame)
        truth = GroundTruth(self.world, frame, part_index, seed)
        clicked = self.perception.accept(frame, click_uv, rng, exclude, truth)
        T_world_grasp = grasp_frame(clicked.grasp_world, approach_world=-clicked.normal_world)
        return ClickAccepted(clicked, self.world.part_at(clicked.grasp_world), T_world_grasp)

    def run(self, accepted: ClickAccepted, controller: ControllerConfig, seed: int, start: EpisodeStart, *,
            part_index: int | None, on_start: Callable[[OpeningController], None] | None = None,
            ) -> TrialOutcome:  # fmt: skip
        """Run the controller from ``accepted`` and score it on part ``part_index`` (None: a part the world does not
        know, :meth:`TrialOutcome.unscored`). ``start`` is what was asked (the episode's header);
        ``on_start(controller)`` is called once the controller exists, before it moves (the app keeps it to stop
        it). An exception that ends the trial closes its episode with the crash and is raised on. With a runs
        directory whose disk has less than MIN_FREE_MB free, the trial is refused before anything moves or is
        recorded (DiskSpaceError, a ValueError: the app's "Click refused")."""
        if self.runs_dir is not None:
            check_free_space(self.runs_dir)
        world, scoring = self.world, ScoringRobot(self.world, self.robot)

        def make(robot: RobotInterface, recorder) -> OpeningController:
            controller_ = OpeningController(robot, world.kinematics, accepted.T_world_grasp, accepted.clicked.prior,
                                            config=controller, observer=self.observer, recorder=recorder,
                                            on_state=self.on_state)  # fmt: skip
            if on_start is not None:
                on_start(controller_)
            return controller_

        def scored(result: TrialResult) -> TrialOutcome:
            if part_index is None:
                return TrialOutcome.unscored(world.model.name, seed, result)
            return score(scoring, part_index, seed, result)

        if self.runs_dir is None:
            return scored(make(scoring, None).run())
        label = f"{world.model.name}-{'x' if part_index is None else part_index}-seed{seed}"
        with EpisodeWriter(new_episode_path(self.runs_dir, label), label=label, **start.as_fields()) as episode:
            recording = RecordingRobot(scoring, episode.write)
            episode.clock = recording.now
            robot, recorder = recording, None
            if self.camera is not None:
                recorder = CameraRecorder(world.camera, episode.write, recording.now, self.camera)
                robot = CameraRecordingRobot(recording, recorder)
                recorder.after_step()  # the scene as the trial starts, at t = 0
            trial = make(robot, episode.write)
            self.episode = episode
            try:
                outcome = scored(trial.run())
                if recorder is not None:
                    recorder.flush()
            except BaseException as err:
                episode.write("end", success=False, reason=f"crash: {err!r}")
                raise
            finally:
                self.episode = None
            episode.write("end", **episode_end(outcome))
        return outcome


@dataclass(frozen=True)
class EpisodeStart:
    """An episode's header (its ``start`` event): what was asked, in the same fields whoever runs the trial -- the
    app's cell or :func:`run_trial`."""

    object: str
    """The model's name."""
    part: str | None
    """The part the trial is scored on (its joint's name), or None: the click's grasp point is on no known part."""
    index: int | None
    """That part's index in the model."""
    seed: int
    pixel: tuple[float, float]
    """[px] the click in the full-resolution camera image."""
    click_world: np.ndarray
    """(3,) [m] the world point clicked (headless: the emulated click; the app: the grasp point)."""
    T_world_grasp: np.ndarray
    """(4, 4) the grasp frame the controller starts from."""
    controller: ControllerConfig
    click: ClickConfig
    segmenter: str
    scene: object | None = None
    """The app's scene choice (sim.cell.SceneChoice); None headless."""
    stance: Placement | None = None
    """Where the robot stood (sim.placement), when placed."""
    faults: FaultConfig | None = None
    """Faults the world injected (headless trials)."""

    def as_fields(self) -> dict:
        """The header as the episode writer's keyword fields."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def episode_end(outcome: TrialOutcome) -> dict:
    """The episode's closing record of a scored trial (pipeline.recording.episode's ``end``)."""
    result = outcome.result
    end = {"t": result.duration, "success": outcome.success, "reason": result.reason,
           "joint_type": result.estimate.joint_type if result.estimate else None}  # fmt: skip
    if outcome.part_index is not None:
        end.update(opened=outcome.opened_fraction, opened_despite_failure=outcome.opened_despite_failure,
                   axis_error_deg=outcome.axis_error_deg, true_joint_type=outcome.true_joint_type,
                   true_twist_B=outcome.true_twist_B)  # fmt: skip
    return end


def score(scoring: ScoringRobot, index: int, seed: int, result: TrialResult) -> TrialOutcome:
    """Compare a finished trial on part ``index`` with the world's ground truth (``scoring``: the robot the
    controller drove, which saw how far each part opened)."""
    world = scoring.world
    part = world.model.parts[index]
    fraction = float(scoring.max_joint_positions[index]) / part.limits[1]
    axis_error, xi_true = float("nan"), None
    if result.estimate is not None:
        xi_true = part.twist_in(screw.inverse_transform(result.estimate.T_world_base) @ world.config.T_world_object)
        R = result.estimate.T_world_base[:3, :3]
        true_dir = R @ (xi_true[3:] if part.joint_type == "revolute" else xi_true[:3])
        true_dir /= np.linalg.norm(true_dir)
        cos = float(np.clip(true_dir @ result.estimate.axis_direction_world, -1.0, 1.0))
        axis_error = float(np.degrees(np.arccos(cos)))
    return TrialOutcome(
        object_name=world.model.name,
        part_name=part.name,
        part_index=index,
        seed=seed,
        result=result,
        opened_fraction=fraction,
        closed_to=float(world.part_joint_positions()[index]),
        true_joint_type=part.joint_type,
        joint_type_correct=result.estimate is not None and result.estimate.joint_type == part.joint_type,
        axis_error_deg=axis_error,
        true_twist_B=xi_true,
        bands=bands(result.log, xi_true) if xi_true is not None else {stage: None for stage in BAND_STAGES},
        marginal_bands=bands(result.log, xi_true, marginal=True) if xi_true is not None else {},
        base_travel=scoring.base_travel,
    )


def log_lines(log: list[StepRecord]) -> list[str]:
    """The per-step estimate log as text lines."""
    lines = [f"{'t [s]':>7} {'state':>6} {'type':>9} {'theta':>7} {'|F| N':>6} {'nF':>2} {'nK':>4}  axis (3 sigma)"]
    for r in log:
        if r.joint_type == "revolute":
            axis, std = r.axis_direction_world, r.band_std[3:]
        else:
            axis, std = r.axis_direction_world, r.band_std[:3]
        axis_text = " ".join(f"{a:+.3f}" for a in axis) + "  (" + " ".join(f"{3 * s:.3f}" for s in std) + ")"
        lines.append(
            f"{r.time:7.2f} {r.state.value:>6} {r.joint_type:>9} {r.theta:7.3f} {r.force:6.1f} "
            f"{r.force_factors:2d} {r.kinematic_measurements:4d}  {axis_text}"
        )
    return lines
