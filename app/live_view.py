"""The operator app's cell, live, where robotics people look: Rerun (``ajar-app --rerun``) and Foxglove
(``ajar-app --foxglove``).

:class:`LiveView` is one of the cell's sinks (sim.cell.Cell.subscribe). On the cell's thread it only stamps each
event with the robot time (the world's, since the scene loaded) and queues it; its own thread turns the events into
the episode's event kinds (pipeline.recording.episode: start, camera, depth, sample, affordance, estimator, solve,
state, result) and hands them to its outputs, each with an ``event(dict)`` method:

- :class:`app.rerun_view.RerunLog` on a Rerun recording (:func:`rerun_stream`: a viewer spawned, a gRPC server
  with the web viewer, a running viewer's address, or an .rrd file written as it goes);
- :class:`FoxgloveLog` on foxglove-sdk's WebSocket server, on the MCAP export's topics
  (pipeline.recording.mcap_export) with Foxglove's own schemas.

When the outputs fall behind, camera frames are dropped (never an estimate or a state): the queue holds
``QUEUE_FRAMES`` of them. A failing output is logged once per kind and never stops the robot.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import queue
import threading
import time
from pathlib import Path

import foxglove
import foxglove.channels as fc
import foxglove.messages as fm
import numpy as np
import rerun as rr
from scipy.spatial.transform import Rotation

from app.rerun_view import CLOUD_STRIDE, RerunLog, estimate_lines
from pipeline.recording.camera import CameraRecordConfig, camera_fields, camera_jpeg, depth_fields, depth_points
from pipeline.recording.mcap_export import IIWA_JOINT_NAMES, MOBILE_JOINT_NAMES
from sim.cell import ClickAccepted, EstimateUpdated, Message, SceneLoaded, Snapshot, StateChanged, TrialEnded

log = logging.getLogger("ajar.live")
QUEUE_FRAMES = 8
"""Camera frames the live view holds for its outputs at most; more are dropped while they catch up."""
JPEG_QUALITY = CameraRecordConfig().jpeg_quality


class LiveView:
    """The cell's events, as episode events, to ``outputs`` (see the module docstring), on a thread of its own.
    ``cell`` is the cell subscribed to (its stance and clock are read on the cell's thread)."""

    def __init__(self, cell, outputs: list) -> None:
        self.cell, self.outputs = cell, list(outputs)
        self._queue: queue.Queue = queue.Queue()
        self._frames = threading.Semaphore(QUEUE_FRAMES)
        self.dropped = 0
        """Camera frames dropped because the outputs were behind."""
        self._failed: set[tuple[int, str]] = set()
        self._offset = self._last_t = 0.0  # [s] the robot time before the loaded scene's (each world starts at 0)
        self._thread = threading.Thread(target=self._run, name="ajar-live-view", daemon=True)
        self._thread.start()
        stance = getattr(cell, "stance", None)  # the scene the cell already loaded, if any
        self._queue.put(({"event": "start", "label": "", "stance": _asdict(stance)}, 0.0, None))

    def __call__(self, event) -> None:
        """The cell's sink: on the cell's thread, stamp and queue (a Snapshot only if there is room). The robot
        time runs on across scene loads (a new world's clock starts at 0)."""
        world = getattr(self.cell, "world", None)
        if isinstance(event, SceneLoaded):
            self._offset = self._last_t
        now = self._offset + (float(world.time) if world is not None else 0.0)
        if isinstance(event, Snapshot):
            if not self._frames.acquire(blocking=False):
                self.dropped += 1
                return
            now = self._offset + event.time
        self._last_t = max(self._last_t, now)
        stance = getattr(self.cell, "stance", None) if isinstance(event, SceneLoaded) else None
        self._queue.put((event, now, stance))

    def close(self, timeout: float = 10.0) -> None:
        """Log what is queued, then stop the thread and close the outputs."""
        self._queue.put(None)
        self._thread.join(timeout)
        for output in self.outputs:
            close = getattr(output, "close", None)
            if close is not None:
                close()

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            event, t, stance = item
            try:
                records = [{**event, "t": t}] if isinstance(event, dict) else list(episode_events(event, t, stance))
            except Exception:  # noqa: BLE001 -- one event that cannot be shown must not end the view
                self._log_once(None, type(event).__name__)
                records = []
            finally:
                if isinstance(event, Snapshot):
                    self._frames.release()
            for record in records:
                for output in self.outputs:
                    try:
                        output.event(record)
                    except Exception:  # noqa: BLE001 -- a broken viewer must not stop the others
                        self._log_once(output, record["event"])

    def _log_once(self, output, kind: str) -> None:
        """Log the exception being handled, once per output (None: the conversion) and event kind."""
        key = (id(output), kind)
        if key not in self._failed:
            self._failed.add(key)
            where = "conversion" if output is None else type(output).__name__
            log.exception("the live view's %s failed on a %s event (further failures of the kind not logged)", where,
                          kind)  # fmt: skip


def episode_events(event, t: float, stance=None):
    """The episode events (dicts, as pipeline.recording.episode writes them) a cell event stands for, at robot time
    ``t`` [s]; ``stance`` (sim.placement.Placement) for a SceneLoaded."""
    if isinstance(event, SceneLoaded):
        yield {"event": "start", "t": t, "label": event.model.name, "stance": _asdict(stance)}
    elif isinstance(event, Snapshot):
        yield {"event": "camera", "t": t, **camera_fields(event.rgb, JPEG_QUALITY)}
        if event.frame is not None:
            f = event.frame
            yield {"event": "depth", "t": t, **depth_fields(f.depth, f.intrinsics, f.T_world_camera)}
        yield {"event": "sample", "t": t, "q": event.q, "wrench": event.wrench, "q_cmd": None}
    elif isinstance(event, ClickAccepted):
        prior = event.clicked.prior
        if prior is not None:
            yield {"event": "affordance", "t": t, "stream": "trial", "points": prior.points_world,
                   "flow": prior.flow_world, "std": prior.std_world}  # fmt: skip
    elif isinstance(event, EstimateUpdated):
        r = event.record
        yield {"event": "estimator", "t": t, "stream": "trial", "T_world_base": r.T_world_base}
        yield {"event": "solve", "t": t, "stream": "trial", "twist": r.twist, "covariance": r.twist_covariance,
               "band_covariance": r.band_covariance, "joint_type": r.joint_type, "theta": r.theta}  # fmt: skip
    elif isinstance(event, StateChanged):
        yield {"event": "state", "t": t, "state": getattr(event.state, "value", str(event.state))}
    elif isinstance(event, TrialEnded):
        outcome = event.outcome
        yield {"event": "result", "t": t, "success": outcome.success, "reason": outcome.result.reason}
    elif isinstance(event, Message):
        yield {"event": "message", "t": t, "text": event.text, "error": event.error}


def _asdict(stance) -> dict | None:
    """A stance (sim.placement.Placement) as the episode's start event records it."""
    return None if stance is None else json.loads(json.dumps(dataclasses.asdict(stance), default=_jsonable))


def _jsonable(value):
    return value.tolist() if isinstance(value, np.ndarray | np.generic) else str(value)


# ------------------------------------------------------------------------------------------------ Rerun
def rerun_stream(target: str):
    """A Rerun recording stream for ``--rerun TARGET``: "spawn" (start the native viewer), "serve" (a gRPC server
    and the web viewer, at Rerun's default ports: 9876 for gRPC, 9090 for the page), a "rerun+http://" address (a
    running viewer), or a path ending in .rrd (written as the app goes)."""
    rec = rr.RecordingStream("ajar")
    if target == "spawn":
        rec.spawn()
    elif target == "serve":
        url = rec.serve_grpc()
        rr.serve_web_viewer(connect_to=url, open_browser=False)
        log.info("Rerun: the web viewer at http://localhost:9090 (gRPC %s)", url)
    elif target.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        rec.connect_grpc(target)
    elif target.endswith(".rrd"):
        Path(target).parent.mkdir(parents=True, exist_ok=True)
        rec.save(target)
    else:
        raise ValueError(f"--rerun {target!r}: give spawn, serve, a rerun+http:// address or a file ending in .rrd")
    return rec


class RerunOutput:
    """:class:`app.rerun_view.RerunLog` on :func:`rerun_stream` ``(target)``, flushed and disconnected at close."""

    def __init__(self, target: str) -> None:
        self.rec = rerun_stream(target)
        self.log = RerunLog(self.rec)

    def event(self, event: dict) -> None:
        self.log.event(event)

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


# ---------------------------------------------------------------------------------------------- Foxglove
FOXGLOVE_TOPICS = {
    "/camera/image/compressed": "foxglove.CompressedImage (JPEG, frame camera)",
    "/camera/points": "foxglove.PointCloud (x, y, z float32, frame world), once a second",
    "/joint_states": "foxglove.JointStates: the robot's joints (a mobile base's x, y, yaw and lift first)",
    "/tf": "foxglove.FrameTransforms: world -> camera, world -> hand, world -> grasp_base",
    "/affordance": "foxglove.PointCloud: the prior's points with flow_x..z and std_x..z",
    "/estimate/axis": "foxglove.SceneUpdate: the estimated axis and its 3-sigma band as line lists",
    "/estimate": "JSON: twist (v, omega), covariance, band_covariance (6 x 6 row-major), joint_type, theta",
    "/wrist_wrench": "JSON: force, torque [N, N m], world frame",
    "/events": "foxglove.Log: state changes, the result, messages",
}
"""The topics of :class:`FoxgloveLog`, the MCAP export's where they have one, and their schemas."""


def _quaternion(R: np.ndarray):
    x, y, z, w = (float(c) for c in Rotation.from_matrix(R).as_quat())
    return fm.Quaternion(x=x, y=y, z=z, w=w)


class FoxgloveLog:
    """Episode events onto foxglove-sdk's WebSocket server (:data:`FOXGLOVE_TOPICS`), stamped with the robot time
    from ``origin_ns`` [ns since the epoch] (default: when the log was made)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, origin_ns: int | None = None) -> None:
        self.server = foxglove.start_server(name="ajar", host=host, port=port)
        self.port = self.server.port
        self.origin_ns = time.time_ns() if origin_ns is None else origin_ns
        self.image = fc.CompressedImageChannel("/camera/image/compressed")
        self.points = fc.PointCloudChannel("/camera/points")
        self.joints = fc.JointStatesChannel("/joint_states")
        self.tf = fc.FrameTransformsChannel("/tf")
        self.affordance = fc.PointCloudChannel("/affordance")
        self.axis = fc.SceneUpdateChannel("/estimate/axis")
        self.estimate = foxglove.Channel("/estimate", message_encoding="json")
        self.wrench = foxglove.Channel("/wrist_wrench", message_encoding="json")
        self.events = fc.LogChannel("/events")
        self._joint_names: list[str] | None = None
        self._T_world_base: np.ndarray | None = None

    def close(self) -> None:
        self.server.stop()

    def _stamp(self, t: float):
        ns = self.origin_ns + round(t * 1e9)
        return ns, fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)

    def _transform(self, stamp, parent: str, child: str, T: np.ndarray):
        return fm.FrameTransform(timestamp=stamp, parent_frame_id=parent, child_frame_id=child,
                                 translation=fm.Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                                 rotation=_quaternion(T[:3, :3]))  # fmt: skip

    def _cloud(self, stamp, columns: np.ndarray, names: tuple[str, ...]):
        table = np.ascontiguousarray(columns, dtype="<f4")
        fields = [fm.PackedElementField(name=n, offset=4 * i, type=fm.PackedElementFieldNumericType.Float32)
                  for i, n in enumerate(names)]  # fmt: skip
        return fm.PointCloud(timestamp=stamp, frame_id="world", pose=fm.Pose(position=fm.Vector3(),
                             orientation=fm.Quaternion(w=1.0)), point_stride=4 * len(names), fields=fields,
                             data=table.tobytes())  # fmt: skip

    def event(self, event: dict) -> None:
        kind, t = event["event"], float(event.get("t") or 0.0)
        ns, stamp = self._stamp(t)
        if kind == "start":
            self._joint_names = _joint_names(event)
        elif kind == "camera":
            self.image.log(fm.CompressedImage(timestamp=stamp, frame_id="camera", data=camera_jpeg(event),
                                              format="jpeg"), log_time=ns)  # fmt: skip
        elif kind == "depth":
            T = np.asarray(event["T_world_camera"], float)
            points = depth_points(event, CLOUD_STRIDE)
            self.points.log(self._cloud(stamp, points, ("x", "y", "z")), log_time=ns)
            self.tf.log(fm.FrameTransforms(transforms=[self._transform(stamp, "world", "camera", T)]), log_time=ns)
        elif kind == "sample":
            self._sample(event, stamp, ns)
        elif kind == "affordance":
            columns = np.hstack([np.asarray(event[k], float) for k in ("points", "flow", "std")])
            names = ("x", "y", "z", "flow_x", "flow_y", "flow_z", "std_x", "std_y", "std_z")
            self.affordance.log(self._cloud(stamp, columns, names), log_time=ns)
        elif kind == "estimator":
            self._T_world_base = np.asarray(event["T_world_base"], float)
            frame = self._transform(stamp, "world", "grasp_base", self._T_world_base)
            self.tf.log(fm.FrameTransforms(transforms=[frame]), log_time=ns)
        elif kind == "solve":
            self._solve(event, stamp, ns)
        else:
            text = {k: v for k, v in event.items() if k not in ("event", "t")}
            self.events.log(fm.Log(timestamp=stamp, level=fm.LogLevel.Info, name=kind,
                                   message=json.dumps(text, default=str)), log_time=ns)  # fmt: skip

    def _sample(self, event: dict, stamp, ns: int) -> None:
        if event.get("q") is not None:
            q = np.asarray(event["q"], float)
            names = self._joint_names if self._joint_names and len(self._joint_names) == len(q) else [
                f"joint_{i}" for i in range(len(q))]  # fmt: skip
            joints = [fm.JointState(name=n, position=float(v)) for n, v in zip(names, q, strict=True)]
            self.joints.log(fm.JointStates(timestamp=stamp, joints=joints), log_time=ns)
        if event.get("wrench") is not None:
            w = np.nan_to_num(np.asarray(event["wrench"], float))
            self.wrench.log({"force": dict(zip("xyz", w[:3].tolist(), strict=True)),
                             "torque": dict(zip("xyz", w[3:].tolist(), strict=True)), "frame_id": "world",
                             "t": event.get("t")}, log_time=ns)  # fmt: skip
        if event.get("p") is not None:
            T = np.eye(4)
            T[:3, 3] = event["p"]
            if event.get("R_world_ee") is not None:
                T[:3, :3] = event["R_world_ee"]
            self.tf.log(fm.FrameTransforms(transforms=[self._transform(stamp, "world", "hand", T)]), log_time=ns)

    def _solve(self, event: dict, stamp, ns: int) -> None:
        def rows(value):
            return None if value is None else np.asarray(value, float).reshape(-1).tolist()

        self.estimate.log({"twist": rows(event["twist"]), "covariance": rows(event["covariance"]),
                           "band_covariance": rows(event.get("band_covariance")), "joint_type": event["joint_type"],
                           "theta": event.get("theta"), "t": event.get("t")}, log_time=ns)  # fmt: skip
        lines = None if self._T_world_base is None else estimate_lines(self._T_world_base, event)
        if lines is None:
            return
        mean, spread = lines

        def lines(segments: np.ndarray, thickness: float, alpha: float):
            points = [fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in segments.reshape(-1, 3)]
            return fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, pose=fm.Pose(
                position=fm.Vector3(), orientation=fm.Quaternion(w=1.0)), thickness=thickness, scale_invariant=False,
                points=points, color=fm.Color(r=0.16, g=0.47, b=1.0, a=alpha))  # fmt: skip

        entity = fm.SceneEntity(timestamp=stamp, frame_id="world", id="axis",
                                lines=[lines(mean, 0.008, 1.0), lines(spread, 0.003, 0.35)])  # fmt: skip
        self.axis.log(fm.SceneUpdate(entities=[entity]), log_time=ns)


def _joint_names(start: dict) -> list[str]:
    stance = start.get("stance") or {}
    return list(MOBILE_JOINT_NAMES if stance.get("base") else IIWA_JOINT_NAMES)
