"""An episode (pipeline.recording.episode) as an MCAP file with ROS 2 messages, for Foxglove and Rerun.

:func:`export_mcap` writes one MCAP file (profile "ros2"): ``ros2msg`` schemas (the standard ROS 2 message
definitions, written out below with their dependencies concatenated as rosbag2 does) and CDR-encoded messages.

Clock: the robot's. Every message's log time, publish time and header stamp is the start event's wall time [s
since the epoch] plus the event's ``"t"``, the robot time [s] since the trial started, in integer nanoseconds: a
file plays at the speed the robot moved (the simulator runs faster or slower than real time). An event without
``"t"`` (the start event; the estimator's in episodes before 2026-12-25) takes the last time before it. An episode
with no ``"t"`` at all is exported on its wall clock, made strictly increasing (the metadata's ``clock`` says
which). Messages are written in the episode's order; times within a topic may repeat (several events at one control
step), and a camera frame's time is up to a frame before the samples written around it (its picture is staged a
frame ahead).

What maps to what (``{S}`` is the estimator's stream prefix: "" for the "trial" stream, "preview/" for the
"preview" stream and so on -- /estimate and /preview/estimate; frames are named alike)::

    sample      /joint_states        sensor_msgs/msg/JointState: measured q (7,) [rad], names lbr_iiwa_joint_1..7;
                                     on a mobile base (11,): base_x, base_y [m], base_yaw [rad], base_lift [m] first
                /joint_commands      sensor_msgs/msg/JointState: commanded q_cmd, the same
                /tf                  world -> base (a mobile base's footprint centre on the floor, heading x): from
                                     the measured base_x, base_y, base_yaw and the robot's root, which the start
                                     event's stance gives (pipeline.control.mobile_base.T_world_root)
                /wrist_wrench        geometry_msgs/msg/WrenchStamped: wrench (6,) [N, N m] in the sensor's frame
                                     "hand" (R_world_ee^T times the recorded world-frame wrench; an episode
                                     without R_world_ee keeps frame "world")
                /tf                  world -> hand: the hand position p (3,) [m] and rotation R_world_ee (3, 3)
                                     (the identity in episodes that did not record it)
    kinematic   /tf                  world -> {S}grasp: T_world_ee (4, 4), the first grasp frame where the part has
                                     carried it
    estimator   /tf                  world -> {S}grasp_base: T_world_base (4, 4), frame B the twists are in
    solve       /{S}estimate         geometry_msgs/msg/TwistWithCovarianceStamped, frame {S}grasp_base: linear = v,
                                     angular = omega, covariance = the marginal (6, 6) row-major; ROS orders it
                                     (x, y, z, rot x, rot y, rot z), the episode's (v, omega) order
                /{S}estimate/band    the same twist with the calibrated band's covariance (where recorded)
                /{S}estimate/info    std_msgs/msg/String: JSON {stream, joint_type, theta, theta_unit}
                /tf                  {S}grasp_base -> {S}axis: a frame whose z axis is the estimated hinge axis
                                     (origin: the axis point nearest the grasp) or sliding direction (origin: the
                                     grasp), from screw.joint_from_twist
    affordance  /{S}affordance       sensor_msgs/msg/PointCloud2, frame "world": float32 fields x, y, z (the
                                     points (N, 3) [m]), flow_x, flow_y, flow_z, std_x, std_y, std_z
    camera      /camera/image/compressed  sensor_msgs/msg/CompressedImage, frame "camera", format "jpeg": the
                                     recorded JPEG as it is (pipeline.recording.camera)
    depth       /camera/points       sensor_msgs/msg/PointCloud2, frame "world": float32 x, y, z of every
                                     ``CLOUD_STRIDE``-th pixel of every ``CLOUD_STRIDE``-th row with depth
                /tf                  world -> camera: T_world_camera (4, 4), the optical frame (x right, y down, z
                                     forward)
    any other   /events              std_msgs/msg/String: the event's JSON line as recorded (start, state,
                                     gripper, force, rollback, slip, result, end, ...)

A sample field that was never read (null) gives no message on its topic; a number recorded as null (NaN or
infinite when recorded) is exported as NaN.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap_ros2.writer import Writer
from scipy.spatial.transform import Rotation

from pipeline import screw
from pipeline.control.mobile_base import BASE_JOINTS, T_world_root, config_from_record
from pipeline.recording.camera import camera_jpeg, depth_points
from pipeline.recording.episode import Episode, export_path, read_episode

IIWA_JOINT_NAMES = tuple(f"lbr_iiwa_joint_{i}" for i in range(1, 8))
MOBILE_JOINT_NAMES = (*BASE_JOINTS, *IIWA_JOINT_NAMES)
"""The iiwa on its mobile base (pipeline.control.mobile_base): the base's joints first."""
MOBILE_BASE_FRAME = "base"
"""The joint names of pybullet's kuka_iiwa/model.urdf, the arm the simulator loads."""
WORLD_FRAME, HAND_FRAME, CAMERA_FRAME = "world", "hand", "camera"
CLOUD_STRIDE = 2
"""The depth cloud keeps every this many pixels across and down: 43k points (0.5 MB) of a 480 x 360 image."""
GRASP_FRAME, BASE_FRAME, AXIS_FRAME = "grasp", "grasp_base", "axis"
TRIAL_STREAM = "trial"

# ------------------------------------------------------------------------------------ message definitions
_SEPARATOR = "=" * 80
_DEFINITIONS = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "std_msgs/String": "string data",
    "sensor_msgs/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "geometry_msgs/Transform": "Vector3 translation\nQuaternion rotation",
    "geometry_msgs/TransformStamped": "std_msgs/Header header\nstring child_frame_id\nTransform transform",
    "geometry_msgs/Wrench": "Vector3 force\nVector3 torque",
    "geometry_msgs/WrenchStamped": "std_msgs/Header header\nWrench wrench",
    "geometry_msgs/Twist": "Vector3 linear\nVector3 angular",
    "geometry_msgs/TwistWithCovariance": "Twist twist\nfloat64[36] covariance",
    "geometry_msgs/TwistWithCovarianceStamped": "std_msgs/Header header\nTwistWithCovariance twist",
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms",
    "sensor_msgs/JointState": (
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort"
    ),
    "sensor_msgs/PointField": (
        "uint8 INT8 = 1\nuint8 UINT8 = 2\nuint8 INT16 = 3\nuint8 UINT16 = 4\nuint8 INT32 = 5\nuint8 UINT32 = 6\n"
        "uint8 FLOAT32 = 7\nuint8 FLOAT64 = 8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count"
    ),
    "sensor_msgs/PointCloud2": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool is_bigendian\n"
        "uint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense"
    ),
}
_TIME_HEADER = ("std_msgs/Header", "builtin_interfaces/Time")
_DEPENDENCIES = {
    "std_msgs/String": (),
    "sensor_msgs/CompressedImage": _TIME_HEADER,
    "sensor_msgs/JointState": _TIME_HEADER,
    "sensor_msgs/PointCloud2": (*_TIME_HEADER, "sensor_msgs/PointField"),
    "geometry_msgs/WrenchStamped": (*_TIME_HEADER, "geometry_msgs/Wrench", "geometry_msgs/Vector3"),
    "geometry_msgs/TwistWithCovarianceStamped": (
        *_TIME_HEADER,
        "geometry_msgs/TwistWithCovariance",
        "geometry_msgs/Twist",
        "geometry_msgs/Vector3",
    ),
    "tf2_msgs/TFMessage": (
        "geometry_msgs/TransformStamped",
        *_TIME_HEADER,
        "geometry_msgs/Transform",
        "geometry_msgs/Vector3",
        "geometry_msgs/Quaternion",
    ),
}


def message_definition(type_name: str) -> str:
    """The ros2msg schema text of ``type_name`` ("pkg/Type"): its definition, then each type it uses after a
    separator line and a ``MSG: pkg/Type`` line."""
    parts = [_DEFINITIONS[type_name]]
    parts += [f"{_SEPARATOR}\nMSG: {dep}\n{_DEFINITIONS[dep]}" for dep in _DEPENDENCIES[type_name]]
    return "\n".join(parts) + "\n"


def _schema_name(type_name: str) -> str:
    """ "pkg/Type" -> "pkg/msg/Type", the name ROS 2 tools give a schema."""
    package, name = type_name.split("/")
    return f"{package}/msg/{name}"


# ------------------------------------------------------------------------------------------------ summary
@dataclass(frozen=True)
class ExportSummary:
    path: Path
    """The MCAP file written."""
    messages: dict[str, int]
    """Messages per topic."""
    start_ns: int
    """[ns since the epoch] the earliest message's log time (the trial's start, on the robot's clock)."""
    end_ns: int
    """[ns since the epoch] the latest message's log time."""
    clock: str = "robot"
    """"robot" (the events' ``t``) or "wall" (an episode that records no ``t``)."""

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9


# ------------------------------------------------------------------------------------------------- export
def export_mcap(episode_path: Path, out_path: Path) -> ExportSummary:
    """Write the episode at ``episode_path`` as an MCAP file at ``out_path`` (replaced if it exists; see the module
    docstring for the topics). Raises ValueError naming the file if it is not a readable episode or an event cannot
    be exported; then nothing is left at ``out_path`` (the file is written beside it and renamed when complete)."""
    episode = read_episode(episode_path)
    with export_path(episode_path, out_path, "MCAP") as tmp, open(tmp, "wb") as file:
        counts, times, clock = _write_episode(episode, file)
        file.flush()
        os.fsync(file.fileno())
    return ExportSummary(Path(out_path), dict(counts), min(times), max(times), clock)


def _write_episode(episode: Episode, file) -> tuple[Counter, list[int], str]:
    """Every event's messages into ``file``; returns the messages per topic, the events' times [ns] and the clock
    they are on."""
    times, clock = _event_times(episode)
    writer = Writer(file)
    writer.add_metadata("ajar_episode", _metadata(episode, clock))
    schemas, counts = {}, Counter()
    root = _robot_root(episode.start)
    for number, (event, ns) in enumerate(zip(episode.events, times, strict=True), 1):
        try:
            messages = list(_messages(event, ns, root))
        except (KeyError, TypeError, ValueError) as err:
            kind = event.get("event")
            raise ValueError(f"{episode.path}: event {number} ({kind!r}) cannot be exported: {err}") from err
        for topic, type_name, message in messages:
            if type_name not in schemas:
                schemas[type_name] = writer.register_msgdef(_schema_name(type_name), message_definition(type_name))
            writer.write_message(topic, schemas[type_name], message, log_time=ns, publish_time=ns)
            counts[topic] += 1
    writer.finish()
    return counts, times, clock


def _metadata(episode: Episode, clock: str) -> dict[str, str]:
    start = episode.start
    return {"source": str(episode.path), "format": str(start.get("format")), "label": str(start.get("label", "")),
            "clock": clock, "torn": str(episode.torn).lower()}  # fmt: skip


def _event_times(episode: Episode) -> tuple[list[int], str]:
    """[ns since the epoch] each event's time and the clock it is on: the start's wall time + the event's robot
    time ``t`` (an event without one: the time before it); where no event has a ``t``, the wall clock, made
    strictly increasing."""
    walls = []
    for number, event in enumerate(episode.events, 1):
        wall = event.get("wall")
        if not _is_time(wall):
            raise ValueError(f"{episode.path}: event {number} has no valid wall time (got {wall!r})")
        walls.append(wall)
    if not any("t" in event for event in episode.events):
        times, last = [], -1
        for wall in walls:
            last = max(_to_ns(wall), last + 1)
            times.append(last)
        return times, "wall"
    origin, times, last = _to_ns(walls[0]), [], 0
    for number, event in enumerate(episode.events, 1):
        if "t" in event:
            if not _is_time(event["t"]):
                raise ValueError(f"{episode.path}: event {number} has no valid robot time t (got {event['t']!r})")
            last = _to_ns(event["t"])
        times.append(origin + last)
    return times, "robot"


def _is_time(value) -> bool:
    """A finite, non-negative number of seconds."""
    return not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value) and value >= 0


def _to_ns(seconds: float) -> int:
    """[s] -> [ns], exact to the nanosecond (seconds * 1e9 in floating point would round to ~256 ns)."""
    whole = math.floor(seconds)
    return whole * 1_000_000_000 + round((seconds - whole) * 1e9)


# ---------------------------------------------------------------------------------------- events -> messages
Message = tuple[str, str, dict]
"""(topic, "pkg/Type", the message as a dict)."""


def _robot_root(start: dict) -> np.ndarray | None:
    """(4, 4) a mobile robot's root link in the world, from the start event's stance (pedestal, base); None for a
    fixed base (or an episode that does not say)."""
    stance = start.get("stance") or {}
    base = stance.get("base")
    if not base:
        return None
    return T_world_root(-float(stance["pedestal"]), config_from_record(base))


def _messages(event: dict, ns: int, root: np.ndarray | None = None) -> Iterator[Message]:
    kind = event["event"]
    prefix = _stream_prefix(event)
    if kind == "sample":
        yield from _sample_messages(event, ns, root)
    elif kind == "kinematic":
        T_world_grasp = _array(event, "T_world_ee", (4, 4))
        yield _tf(ns, WORLD_FRAME, prefix + GRASP_FRAME, T_world_grasp)
    elif kind == "estimator":
        yield _tf(ns, WORLD_FRAME, prefix + BASE_FRAME, _array(event, "T_world_base", (4, 4)))
    elif kind == "solve":
        yield from _solve_messages(event, ns, prefix)
    elif kind == "affordance":
        yield f"/{prefix}affordance", "sensor_msgs/PointCloud2", _point_cloud(event, ns)
    elif kind == "camera":
        message = {"header": _header(ns, CAMERA_FRAME), "format": "jpeg", "data": camera_jpeg(event)}
        yield "/camera/image/compressed", "sensor_msgs/CompressedImage", message
    elif kind == "depth":
        yield _tf(ns, WORLD_FRAME, CAMERA_FRAME, _array(event, "T_world_camera", (4, 4)))
        yield "/camera/points", "sensor_msgs/PointCloud2", _depth_cloud(event, ns)
    else:
        yield "/events", "std_msgs/String", {"data": json.dumps(event)}


def _stream_prefix(event: dict) -> str:
    stream = event.get("stream") or TRIAL_STREAM
    return "" if stream == TRIAL_STREAM else f"{stream}/"


def _sample_messages(event: dict, ns: int, root: np.ndarray | None = None) -> Iterator[Message]:
    names = IIWA_JOINT_NAMES if root is None else MOBILE_JOINT_NAMES
    for key, topic in (("q", "/joint_states"), ("q_cmd", "/joint_commands")):
        if event.get(key) is not None:
            q = _array(event, key, (len(names),))  # [rad, m]
            message = {"header": _header(ns), "name": list(names), "position": q.tolist()}
            yield topic, "sensor_msgs/JointState", message
            if key == "q" and root is not None and np.isfinite(q[:3]).all():
                T_root_base = screw.exp(np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 1.0], float(q[2]))
                T_root_base[:2, 3] = q[:2]
                yield _tf(ns, WORLD_FRAME, MOBILE_BASE_FRAME, root @ T_root_base)
    R_world_hand = _array(event, "R_world_ee", (3, 3)) if event.get("R_world_ee") is not None else None
    if event.get("wrench") is not None:
        wrench_world = _array(event, "wrench", (6,))  # force [N], torque [N m], world frame
        if R_world_hand is None:  # an older episode: the hand's rotation was not recorded
            frame, force, torque = WORLD_FRAME, wrench_world[:3], wrench_world[3:]
        else:  # the sensor's frame: the hand
            frame, force, torque = HAND_FRAME, R_world_hand.T @ wrench_world[:3], R_world_hand.T @ wrench_world[3:]
        message = {"force": _vector3(force), "torque": _vector3(torque)}
        yield "/wrist_wrench", "geometry_msgs/WrenchStamped", {"header": _header(ns, frame), "wrench": message}
    if event.get("p") is not None:
        T_world_hand = np.eye(4)
        T_world_hand[:3, 3] = _array(event, "p", (3,))
        if R_world_hand is not None:
            T_world_hand[:3, :3] = R_world_hand
        yield _tf(ns, WORLD_FRAME, HAND_FRAME, T_world_hand)


def _solve_messages(event: dict, ns: int, prefix: str) -> Iterator[Message]:
    twist = _array(event, "twist", (6,))  # (v, omega) in frame B
    joint_type = str(event["joint_type"])
    base_frame = prefix + BASE_FRAME
    for key, suffix in (("covariance", ""), ("band_covariance", "/band")):
        if key == "covariance" or event.get(key) is not None:
            covariance = _array(event, key, (6, 6))
            message = {"header": _header(ns, base_frame), "twist": _twist_with_covariance(twist, covariance)}
            yield f"/{prefix}estimate{suffix}", "geometry_msgs/TwistWithCovarianceStamped", message
    info = {"stream": event.get("stream"), "joint_type": joint_type, "theta": event.get("theta"),
            "theta_unit": "m" if joint_type == "prismatic" else "rad"}  # fmt: skip
    yield f"/{prefix}estimate/info", "std_msgs/String", {"data": json.dumps(info)}
    T_base_axis = _T_base_axis(twist, joint_type)
    if T_base_axis is not None:
        yield _tf(ns, base_frame, prefix + AXIS_FRAME, T_base_axis)


def _T_base_axis(twist_B: np.ndarray, joint_type: str) -> np.ndarray | None:
    """(4, 4) a frame in B whose z axis is the joint's axis (revolute: at the axis point nearest B's origin) or
    sliding direction (prismatic: at B's origin); None for a twist that describes no motion."""
    if not np.isfinite(twist_B).all() or not np.any(twist_B[3:] if joint_type == "revolute" else twist_B[:3]):
        return None
    # the recorded joint type decides, whatever screw's default threshold would say of this twist
    joint = screw.joint_from_twist(twist_B, threshold=math.inf if joint_type == "prismatic" else 0.0)
    T = np.eye(4)
    T[:3, :3] = _rotation_with_z(joint.axis_direction)
    T[:3, 3] = joint.axis_point
    return T


def _rotation_with_z(z: np.ndarray) -> np.ndarray:
    """(3, 3) a rotation whose third column is the unit vector ``z`` (3,)."""
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


_CLOUD_FIELDS = ("x", "y", "z", "flow_x", "flow_y", "flow_z", "std_x", "std_y", "std_z")
_FLOAT32 = 7  # sensor_msgs/PointField.FLOAT32


def _point_cloud(event: dict, ns: int) -> dict:
    """The affordance's points, flow and std (N, 3) each, world frame, as one float32 PointCloud2 row."""
    points_world = _array(event, "points", (None, 3))
    columns = [points_world, _array(event, "flow", points_world.shape), _array(event, "std", points_world.shape)]
    table = np.ascontiguousarray(np.hstack(columns), dtype="<f4")  # (N, 9) little-endian
    step = 4 * len(_CLOUD_FIELDS)
    return {
        "header": _header(ns, WORLD_FRAME), "height": 1, "width": len(table),
        "fields": [{"name": name, "offset": 4 * i, "datatype": _FLOAT32, "count": 1}
                   for i, name in enumerate(_CLOUD_FIELDS)],
        "is_bigendian": False, "point_step": step, "row_step": step * len(table), "data": table.tobytes(),
        "is_dense": bool(np.isfinite(points_world).all()),
    }  # fmt: skip


def _depth_cloud(event: dict, ns: int) -> dict:
    """A depth event's world points (every CLOUD_STRIDE-th pixel and row) as an x, y, z float32 PointCloud2."""
    for key, shape in (("intrinsics", (3, 3)), ("T_world_camera", (4, 4))):
        _array(event, key, shape)  # a wrong shape is a ValueError naming the field
    table = np.ascontiguousarray(depth_points(event, CLOUD_STRIDE), dtype="<f4")
    return {
        "header": _header(ns, WORLD_FRAME), "height": 1, "width": len(table),
        "fields": [{"name": name, "offset": 4 * i, "datatype": _FLOAT32, "count": 1} for i, name in enumerate("xyz")],
        "is_bigendian": False, "point_step": 12, "row_step": 12 * len(table), "data": table.tobytes(),
        "is_dense": True,
    }  # fmt: skip


# ------------------------------------------------------------------------------------------- message parts
def _header(ns: int, frame_id: str = "") -> dict:
    return {"stamp": {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}, "frame_id": frame_id}


def _vector3(v: np.ndarray) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _twist_with_covariance(twist: np.ndarray, covariance: np.ndarray) -> dict:
    """``twist`` (6,) (v, omega) and its ``covariance`` (6, 6) in that order, which is ROS's (x, y, z, rot x, ...)."""
    return {"twist": {"linear": _vector3(twist[:3]), "angular": _vector3(twist[3:])},
            "covariance": covariance.reshape(36).tolist()}  # fmt: skip


def _tf(ns: int, parent: str, child: str, T_parent_child: np.ndarray) -> Message:
    """A /tf message holding one transform: ``T_parent_child`` (4, 4), the child frame's pose in the parent."""
    x, y, z, w = (float(c) for c in Rotation.from_matrix(T_parent_child[:3, :3]).as_quat())
    transform = {"translation": _vector3(T_parent_child[:3, 3]), "rotation": {"x": x, "y": y, "z": z, "w": w}}
    stamped = {"header": _header(ns, parent), "child_frame_id": child, "transform": transform}
    return "/tf", "tf2_msgs/TFMessage", {"transforms": [stamped]}


def _array(event: dict, key: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """``event[key]`` as a float64 array of ``shape`` (None: any length); nulls (non-finite when recorded) are NaN."""
    value = event[key]
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{key} is not an array of numbers: {err}") from err
    if array.ndim != len(shape) or any(n is not None and n != m for n, m in zip(shape, array.shape, strict=True)):
        wanted = str(tuple("N" if n is None else n for n in shape)).replace("'", "")  # (7,), (N, 3)
        raise ValueError(f"{key} must have shape {wanted}, got {array.shape}")
    return array
