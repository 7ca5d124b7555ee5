"""Trials in Rerun (rerun-sdk): an episode written as a .rrd file (``ajar export FILE --rrd OUT.rrd``), and the
operator app's trials as they happen (``ajar-app --rerun``: app.live_view).

:class:`RerunLog` turns episode events (pipeline.recording.episode) into Rerun entities on the ``robot`` timeline
(the events' ``t`` [s]; an event without one, the time before it), world frame, z up::

    world/camera          Transform3D: T_world_camera (depth events)
    world/camera/image    Pinhole (K, the image size) and EncodedImage: the recorded JPEG frames (camera events)
    world/cloud           Points3D: the depth image's points, every CLOUD_STRIDE-th pixel, coloured from the frame
    world/affordance      Points3D: the vision prior's points, coloured by their flow's std (green: certain)
    world/affordance/flow Arrows3D: the flow of FLOW_ARROWS of them, FLOW_LENGTH long, coloured alike
    world/estimate/axis   LineStrips3D: the estimated hinge axis or sliding direction (app.scene_view.axis_lines)
    world/estimate/band   LineStrips3D: the same for the twist at the calibrated band's 3 sigma
    world/robot           LineStrips3D: the arm's joints 2..7 and the hand, from the sample's joint states
    world/hand            Transform3D: the hand's pose
    world/hand_force      Arrows3D: the wrist force at the hand, FORCE_SCALE m per N
    plots/force/x, y, z   Scalars [N]: the wrist force, world frame
    plots/theta           Scalars [rad or m]: the estimated configuration
    events                TextLog: state changes, the result and whatever else the episode records

Only the trial's stream is drawn (the "preview" estimate is the same vision before the grasp).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import rerun as rr

from app.scene_view import axis_lines, uncertainty_colours
from pipeline.control.mobile_base import config_from_record
from pipeline.control.motion import ArmKinematics
from pipeline.recording.camera import camera_jpeg, decode_camera, decode_depth, depth_points
from pipeline.recording.episode import export_path, read_episode
from sim.world import TOOL_OFFSET

TIMELINE = "robot"
"""The timeline every entity is logged on: the robot's time [s] since the trial started."""
CLOUD_STRIDE = 2
FLOW_ARROWS, FLOW_LENGTH = 300, 0.06  # [m]
FORCE_SCALE = 0.01
"""[m/N] a wrist force's arrow length."""
AXIS_LENGTH = 0.6
"""[m] the estimated axis' drawn length."""
TRIAL_STREAM = "trial"


def _kinematics(start: dict) -> ArmKinematics:
    """The recorded robot: the iiwa on its mobile base where the start event's stance has one, else on its own."""
    stance = start.get("stance") or {}
    base = stance.get("base")
    if not base:
        return ArmKinematics(tool_offset=TOOL_OFFSET)
    return ArmKinematics.mobile(-float(stance["pedestal"]), config_from_record(base), tool_offset=TOOL_OFFSET)


class RerunLog:
    """Episode events into a Rerun recording ``rec`` (see the module docstring for what goes where)."""

    def __init__(self, rec: rr.RecordingStream) -> None:
        self.rec = rec
        self.t = 0.0
        """[s] the robot time of the last event logged."""
        self._kin: ArmKinematics | None = None
        self._T_world_base: np.ndarray | None = None  # the trial stream's frame B
        self._last_camera: dict | None = None
        self.frames = 0
        """Camera frames logged."""

    def event(self, event: dict) -> None:
        """Log one episode event (as recorded, or as an EpisodeWriter is handed it); an unknown kind goes to the text
        log."""
        kind = event.get("event")
        t = event.get("t")
        if isinstance(t, int | float) and not isinstance(t, bool) and np.isfinite(t):
            self.t = float(t)
        self.rec.set_time(TIMELINE, duration=self.t)
        handler = getattr(self, f"_{kind}", None)
        if handler is not None and kind in HANDLED:
            handler(event)
        else:
            text = {k: v for k, v in event.items() if k not in ("event", "wall", "t")}
            self.rec.log("events", rr.TextLog(f"{kind}: {str(text)[:500]}"))

    def _start(self, event: dict) -> None:
        self._kin = _kinematics(event)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.rec.log("events", rr.TextLog(f"start: {event.get('label', '')}"))

    def _camera(self, event: dict) -> None:
        self._last_camera = event
        self.rec.log("world/camera/image", rr.EncodedImage(contents=camera_jpeg(event), media_type="image/jpeg"))
        self.frames += 1

    def _depth(self, event: dict) -> None:
        K, T = np.asarray(event["intrinsics"], float), np.asarray(event["T_world_camera"], float)
        self.rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        self.rec.log("world/camera/image", rr.Pinhole(image_from_camera=K, resolution=[event["width"], event["height"]],
                                                      camera_xyz=rr.ViewCoordinates.RDF))  # fmt: skip
        depth = decode_depth(event)
        points, colours = depth_points(event, CLOUD_STRIDE, depth), None
        if self._last_camera is not None and self._last_camera.get("t") == event.get("t"):  # its colour frame
            rgb = decode_camera(self._last_camera)
            if rgb.shape[:2] == depth.shape:
                colours = rgb[::CLOUD_STRIDE, ::CLOUD_STRIDE][depth[::CLOUD_STRIDE, ::CLOUD_STRIDE] > 0]
        self.rec.log("world/cloud", rr.Points3D(points, colors=colours, radii=0.003))

    def _affordance(self, event: dict) -> None:
        if (event.get("stream") or TRIAL_STREAM) != TRIAL_STREAM:
            return
        points, flow, std = (np.asarray(event[k], float) for k in ("points", "flow", "std"))
        colours = uncertainty_colours(std)
        self.rec.log("world/affordance", rr.Points3D(points, colors=colours, radii=0.004))
        keep = np.random.default_rng(0).choice(len(points), min(len(points), FLOW_ARROWS), replace=False)
        unit = flow[keep] / np.maximum(np.linalg.norm(flow[keep], axis=1, keepdims=True), 1e-12)
        self.rec.log("world/affordance/flow", rr.Arrows3D(origins=points[keep], vectors=FLOW_LENGTH * unit,
                                                          colors=colours[keep]))  # fmt: skip

    def _estimator(self, event: dict) -> None:
        if (event.get("stream") or TRIAL_STREAM) == TRIAL_STREAM:
            self._T_world_base = np.asarray(event["T_world_base"], float)

    def _solve(self, event: dict) -> None:
        if (event.get("stream") or TRIAL_STREAM) != TRIAL_STREAM or self._T_world_base is None:
            return
        lines = estimate_lines(self._T_world_base, event)
        if lines is None:
            return
        mean, spread = lines
        self.rec.log("world/estimate/axis", rr.LineStrips3D(mean, colors=[[40, 120, 255]], radii=0.004))
        self.rec.log("world/estimate/band", rr.LineStrips3D(spread, colors=[[40, 120, 255, 90]], radii=0.0015))
        if event.get("theta") is not None:
            self.rec.log("plots/theta", rr.Scalars(float(event["theta"])))

    def _sample(self, event: dict) -> None:
        if event.get("q") is not None and self._kin is not None and len(event["q"]) == self._kin.dof:
            q = np.asarray(event["q"], float)
            if np.isfinite(q).all():
                chain = np.vstack([self._kin.points_world(q), self._kin.T_world_ee(q)[:3, 3]])
                self.rec.log("world/robot", rr.LineStrips3D([chain], colors=[[255, 140, 0]], radii=0.02))
        p, R = event.get("p"), event.get("R_world_ee")
        if p is None and event.get("q") is not None and self._kin is not None and len(event["q"]) == self._kin.dof:
            T = self._kin.T_world_ee(np.asarray(event["q"], float))  # the live view's snapshots: joints only
            p, R = T[:3, 3], T[:3, :3]
        if p is not None:
            p = np.asarray(p, float)
            R = np.asarray(R, float) if R is not None else np.eye(3)
            self.rec.log("world/hand", rr.Transform3D(translation=p, mat3x3=R))
            if event.get("wrench") is not None:
                force = np.nan_to_num(np.asarray(event["wrench"], float)[:3])
                self.rec.log("world/hand_force", rr.Arrows3D(origins=[p], vectors=[FORCE_SCALE * force],
                                                             colors=[[230, 30, 30]]))  # fmt: skip
                for axis, value in zip("xyz", force, strict=True):
                    self.rec.log(f"plots/force/{axis}", rr.Scalars(float(value)))

    def _state(self, event: dict) -> None:
        self.rec.log("events", rr.TextLog(f"state: {event.get('state')}"))


HANDLED = frozenset({"start", "camera", "depth", "affordance", "estimator", "solve", "sample", "state"})
"""Event kinds with their own entities; every other goes to the ``events`` text log."""


def estimate_lines(T_world_base: np.ndarray, solve: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """A solve event's estimated axis (1, 2, 3) and its 3-sigma band's lines (M, 2, 3) [m], world frame
    (app.scene_view.axis_lines, from the band's covariance, else the marginal); None for a non-finite estimate."""
    band = solve.get("band_covariance")
    band = solve["covariance"] if band is None else band
    record = SimpleNamespace(T_world_base=T_world_base, twist=np.asarray(solve["twist"], float),
                             band_covariance=np.asarray(band, float), joint_type=solve["joint_type"])  # fmt: skip
    if not (np.isfinite(record.twist).all() and np.isfinite(record.band_covariance).all()):
        return None
    return axis_lines(record, AXIS_LENGTH)


@dataclass(frozen=True)
class RrdSummary:
    path: Path
    events: int
    frames: int
    """Camera frames written."""
    duration_s: float
    """[s] the robot time the file spans."""


def export_rrd(episode_path: Path, out_path: Path) -> RrdSummary:
    """Write the episode at ``episode_path`` as a Rerun file at ``out_path`` (replaced if it exists). ValueError
    naming the file if it is not a readable episode; then nothing is left at ``out_path`` (written beside it and
    renamed when complete)."""
    episode = read_episode(episode_path)
    with export_path(episode_path, out_path, "Rerun") as tmp:
        rec = rr.RecordingStream("ajar", recording_id=Path(episode_path).name)
        rec.save(str(tmp))
        log = RerunLog(rec)
        for number, event in enumerate(episode.events, 1):
            try:
                log.event(event)
            except (KeyError, TypeError, ValueError) as err:
                raise ValueError(f"{episode_path}: event {number} ({event.get('event')!r}) cannot be exported: "
                                 f"{err}") from err  # fmt: skip
        rec.flush()
        rec.disconnect()
    return RrdSummary(Path(out_path), len(episode.events), log.frames, log.t)
