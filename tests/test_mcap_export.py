"""Episodes as MCAP (pipeline.recording.mcap_export): written with ROS 2 schemas, read back with mcap's own reader."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from pipeline import screw
from pipeline.recording.episode import EpisodeWriter, read_episode
from pipeline.recording.mcap_export import IIWA_JOINT_NAMES, export_mcap

_DRAW = np.random.default_rng(7)  # draws the constants below once, at import: no test draws from it
T_WORLD_BASE = np.eye(4)
T_WORLD_BASE[:3, :3] = Rotation.from_euler("zyx", [0.4, -0.2, 0.1]).as_matrix()
T_WORLD_BASE[:3, 3] = [0.7, 0.15, 0.25]
AXIS_B, AXIS_POINT_B = np.array([0.0, 0.6, 0.8]), np.array([0.0, 0.0, 0.0])  # revolute, trial stream
AXIS_POINT_B[:] = np.cross(AXIS_B, [0.3, 0.0, 0.0])  # a point on the axis, perpendicular to it: the nearest one
SLIDE_B = np.array([1.0, 0.0, 0.0])  # prismatic, preview stream
COVARIANCE = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]) * 1e-3  # (v, omega) order
COVARIANCE[0, 5] = COVARIANCE[5, 0] = 7e-4
Q = [_DRAW.uniform(-1, 1, 7) for _ in range(3)]
WRENCH = np.array([1.5, -2.5, 3.5, 0.1, -0.2, 0.3])
R_WORLD_HAND = Rotation.from_euler("xyz", [0.3, -0.5, 1.2]).as_matrix()  # the second sample's hand rotation
P_HAND = np.array([0.6, 0.1, 0.3])
POINTS, FLOW, STD = _DRAW.uniform(0, 1, (5, 3)), _DRAW.normal(0, 0.01, (5, 3)), np.full((5, 3), 0.002)
STD[2, 1] = np.nan  # recorded as null


def _T_world_ee(k: int) -> np.ndarray:
    return T_WORLD_BASE @ screw.exp(screw.twist_from_joint("revolute", AXIS_B, AXIS_POINT_B), 0.1 * k)


def _write_episode(path: Path) -> Path:
    """An episode with a handful of synthetic events of each kind, written the way the controller writes them."""
    twist_revolute = screw.twist_from_joint("revolute", AXIS_B, AXIS_POINT_B)
    twist_prismatic = screw.twist_from_joint("prismatic", SLIDE_B)
    with EpisodeWriter(path, label="mcap test") as episode:
        episode.write("estimator", stream="preview", T_world_base=T_WORLD_BASE, config={})
        episode.write("affordance", stream="preview", points=POINTS, flow=FLOW, std=STD)
        episode.write("solve", stream="preview", t=0.0, twist=twist_prismatic, covariance=COVARIANCE,
                      band_covariance=2 * COVARIANCE, joint_type="prismatic", theta=0.0)  # fmt: skip
        episode.write("estimator", stream="trial", T_world_base=T_WORLD_BASE, config={})
        episode.write("sample", t=0.03, q=Q[0], q_cmd=Q[0] + 0.01, wrench=None, p=None)  # nothing read yet
        episode.write("gripper", t=0.05, closed=True, held=True)
        for k in (1, 2):
            R = None if k == 1 else R_WORLD_HAND  # the first as an episode from before R_world_ee was recorded
            episode.write("sample", t=0.1 * k, q=Q[k], q_cmd=Q[k], wrench=WRENCH * k, p=P_HAND * k, R_world_ee=R)
            episode.write("kinematic", stream="trial", T_world_ee=_T_world_ee(k))
            episode.write("solve", stream="trial", t=0.1 * k, twist=twist_revolute, covariance=COVARIANCE * k,
                          joint_type="revolute", theta=0.1 * k)  # fmt: skip
        episode.write("force", stream="trial", force=[0.0, 1.0, 0.0], contact=P_HAND, one_sided=True)
        episode.write("rollback", stream="trial", t=0.3, keep_kinematic=1)
        episode.write("end", t=0.4, success=True, reason="limit")
    return path


def _read_mcap(path: Path) -> dict[str, list]:
    """topic -> [(log_time, publish_time, decoded message)] in the order they are in the file."""
    topics = defaultdict(list)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            topics[channel.topic].append((message.log_time, message.publish_time, decoded))
    return topics


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mcap")
    episode_path = _write_episode(tmp / "a.episode.jsonl")
    summary = export_mcap(episode_path, tmp / "out" / "a.mcap")
    return read_episode(episode_path), summary, _read_mcap(tmp / "out" / "a.mcap")


def _stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def _transforms(topics, child: str) -> list:
    return [tf for _, _, msg in topics["/tf"] for tf in msg.transforms if tf.child_frame_id == child]


def _matrix(transform) -> np.ndarray:
    r, t = transform.rotation, transform.translation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([r.x, r.y, r.z, r.w]).as_matrix()
    T[:3, 3] = [t.x, t.y, t.z]
    return T


def test_message_counts_per_topic_follow_the_events(exported):
    _, summary, topics = exported
    counts = {topic: len(messages) for topic, messages in topics.items()}
    assert counts == {
        "/joint_states": 3, "/joint_commands": 3, "/wrist_wrench": 2,  # the first sample had no wrench yet
        "/tf": 2 + 2 + 2 + 3,  # estimators, hand positions (not in the first sample), kinematics, solves' axes
        "/estimate": 2, "/estimate/info": 2,  # no /estimate/band: the trial's solves recorded no band
        "/preview/estimate": 1, "/preview/estimate/band": 1, "/preview/estimate/info": 1, "/preview/affordance": 1,
        "/events": 5,  # start, gripper, force, rollback, end
    }  # fmt: skip
    assert summary.messages == counts


def test_times_are_the_robot_clock_in_integer_ns_from_the_start(exported):
    """The trial's start (its wall time) plus each event's robot time t: the file plays at the robot's speed."""
    episode, summary, topics = exported
    origin = round(episode.start["wall"] * 1e9)
    for topic, messages in topics.items():
        times = [log for log, _, _ in messages]
        assert all(isinstance(t, int) for t in times)
        assert all(a <= b for a, b in zip(times, times[1:], strict=False)), topic
        assert all(publish == log for log, publish, _ in messages)
    for log, _, msg in topics["/joint_states"] + topics["/estimate"]:
        assert _stamp_ns(msg.header) == log
    robot = [origin + round(e["t"] * 1e9) for e in episode.of("sample")]
    assert [log for log, _, _ in topics["/joint_states"]] == pytest.approx(robot, abs=1000)
    assert summary.clock == "robot" and summary.start_ns == pytest.approx(origin, abs=1000)
    assert summary.duration_s == pytest.approx(episode.end["t"], abs=1e-6)  # 0.4 s, whatever the wall clock did


def test_an_event_without_robot_time_takes_the_time_before_it(exported):
    episode, _, topics = exported
    origin = round(episode.start["wall"] * 1e9)
    # the trial's estimator event (no t) follows the preview's solve at t = 0; its kinematic events follow samples
    grasps = [log for log, _, msg in topics["/tf"] if msg.transforms[0].child_frame_id == "grasp"]
    assert grasps == pytest.approx([origin + 100_000_000, origin + 200_000_000], abs=1000)


def test_an_episode_without_robot_times_is_exported_on_its_wall_clock(tmp_path):
    path = tmp_path / "c.episode.jsonl"
    with EpisodeWriter(path) as episode:
        for k in range(3):
            episode.write("sample", q=[0.1 * k] * 7, q_cmd=None, wrench=None, p=None)
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    lines[2]["wall"] = lines[3]["wall"] = lines[1]["wall"] - 1.0  # the wall clock stepped back a second, then held
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    summary = export_mcap(path, tmp_path / "c.mcap")
    times = [log for log, _, _ in _read_mcap(tmp_path / "c.mcap")["/joint_states"]]
    assert np.diff(times).tolist() == [1, 1] and summary.clock == "wall"


def test_joint_states_and_wrench_hold_the_samples(exported):
    _, _, topics = exported
    _, _, first = topics["/joint_states"][0]
    assert list(first.name) == list(IIWA_JOINT_NAMES) == [f"lbr_iiwa_joint_{i}" for i in range(1, 8)]
    assert np.array(first.position) == pytest.approx(Q[0], abs=1e-15)
    assert topics["/joint_commands"][0][2].position[3] == pytest.approx(Q[0][3] + 0.01, abs=1e-15)
    _, _, old = topics["/wrist_wrench"][0]  # the second sample, no hand rotation recorded: the world frame
    assert old.header.frame_id == "world"
    assert (old.wrench.force.y, old.wrench.torque.z) == pytest.approx((-2.5, 0.3), abs=1e-15)
    _, _, wrench = topics["/wrist_wrench"][1]  # the third sample: WRENCH * 2, in the sensor's (hand) frame
    assert wrench.header.frame_id == "hand"
    force = [wrench.wrench.force.x, wrench.wrench.force.y, wrench.wrench.force.z]
    torque = [wrench.wrench.torque.x, wrench.wrench.torque.y, wrench.wrench.torque.z]
    assert force == pytest.approx(R_WORLD_HAND.T @ (2 * WRENCH[:3]), abs=1e-12)
    assert torque == pytest.approx(R_WORLD_HAND.T @ (2 * WRENCH[3:]), abs=1e-12)
    assert R_WORLD_HAND @ np.array(force) == pytest.approx(2 * WRENCH[:3], abs=1e-12)  # the same force, turned


def test_tf_holds_the_hand_grasp_base_and_estimated_axis(exported):
    _, _, topics = exported
    hand = _transforms(topics, "hand")
    assert [tf.header.frame_id for tf in hand] == ["world", "world"]
    assert [hand[1].transform.translation.x, hand[1].transform.translation.z] == pytest.approx([1.2, 0.6], abs=1e-15)
    assert _matrix(hand[0].transform)[:3, :3] == pytest.approx(np.eye(3), abs=1e-15)  # not recorded
    assert _matrix(hand[1].transform)[:3, :3] == pytest.approx(R_WORLD_HAND, abs=1e-12)
    grasp = _transforms(topics, "grasp")
    assert len(grasp) == 2 and grasp[0].header.frame_id == "world"
    assert _matrix(grasp[1].transform) == pytest.approx(_T_world_ee(2), abs=1e-12)
    base = _transforms(topics, "grasp_base")
    assert len(base) == 1 and _matrix(base[0].transform) == pytest.approx(T_WORLD_BASE, abs=1e-12)
    axis = _transforms(topics, "axis")  # revolute: z along the hinge axis, at the axis point nearest the grasp
    assert len(axis) == 2 and axis[0].header.frame_id == "grasp_base"
    T_base_axis = _matrix(axis[0].transform)
    assert T_base_axis[:3, 2] == pytest.approx(AXIS_B, abs=1e-12)
    assert T_base_axis[:3, 3] == pytest.approx(AXIS_POINT_B, abs=1e-12)
    slide = _transforms(topics, "preview/axis")  # prismatic: z along the sliding direction, at the grasp
    assert len(slide) == 1 and slide[0].header.frame_id == "preview/grasp_base"
    assert _matrix(slide[0].transform)[:3, 2] == pytest.approx(SLIDE_B, abs=1e-12)
    assert _matrix(slide[0].transform)[:3, 3] == pytest.approx(np.zeros(3), abs=1e-12)


def test_estimate_carries_the_twist_and_its_covariance_in_ros_order(exported):
    episode, _, topics = exported
    solve = episode.of("solve")[2]  # the trial stream's second solve
    _, _, msg = topics["/estimate"][1]
    assert msg.header.frame_id == "grasp_base"
    twist = msg.twist.twist
    assert [twist.linear.x, twist.linear.y, twist.linear.z] == pytest.approx(solve["twist"][:3], abs=1e-15)
    assert twist.angular.y == pytest.approx(AXIS_B[1], abs=1e-15)
    covariance = np.array(msg.twist.covariance)
    assert covariance.shape == (36,)
    assert (covariance[0], covariance[35], covariance[5]) == pytest.approx((2e-3, 12e-3, 14e-4), abs=1e-15)
    band = topics["/preview/estimate/band"][0][2]
    assert band.twist.covariance[7] == pytest.approx(4e-3, abs=1e-15)  # 2 * var(v_y)
    info = json.loads(topics["/estimate/info"][1][2].data)
    assert info == {"stream": "trial", "joint_type": "revolute", "theta": pytest.approx(0.2), "theta_unit": "rad"}


def test_affordance_is_a_point_cloud_with_flow_and_std(exported):
    _, _, topics = exported
    _, _, cloud = topics["/preview/affordance"][0]
    assert cloud.header.frame_id == "world" and (cloud.height, cloud.width, cloud.point_step) == (1, 5, 36)
    assert [f.name for f in cloud.fields][:3] == ["x", "y", "z"] and cloud.fields[3].offset == 12
    assert all(f.datatype == 7 and f.count == 1 for f in cloud.fields)  # FLOAT32
    table = np.frombuffer(bytes(cloud.data), dtype="<f4").reshape(5, 9)
    assert table[3, :3] == pytest.approx(POINTS[3], abs=1e-6)
    assert table[1, 3:6] == pytest.approx(FLOW[1], abs=1e-7)
    assert np.isnan(table[2, 7]) and table[2, 6] == pytest.approx(0.002)


def test_other_events_go_to_events_as_recorded(exported):
    episode, _, topics = exported
    recorded = [json.loads(msg.data) for _, _, msg in topics["/events"]]
    assert [e["event"] for e in recorded] == ["start", "gripper", "force", "rollback", "end"]
    assert recorded[3] == episode.of("rollback")[0]


def test_a_file_that_is_not_an_episode_is_refused_and_nothing_is_left(tmp_path):
    bad = tmp_path / "notes.episode.jsonl"
    bad.write_text("hello\n")
    with pytest.raises(ValueError, match="notes.episode.jsonl is not an Ajar episode"):
        export_mcap(bad, tmp_path / "notes.mcap")
    with pytest.raises(ValueError, match="missing.episode.jsonl"):
        export_mcap(tmp_path / "missing.episode.jsonl", tmp_path / "missing.mcap")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.episode.jsonl"]


def test_a_bad_event_names_the_file_and_event_and_leaves_the_old_output(tmp_path):
    path = tmp_path / "b.episode.jsonl"
    with EpisodeWriter(path) as episode:
        episode.write("sample", t=0.0, q=[0.1] * 7, q_cmd=None, wrench=None, p=None)
        episode.write("sample", t=0.1, q=[0.1] * 6, q_cmd=None, wrench=None, p=None)  # six joints
    out = tmp_path / "b.mcap"
    out.write_bytes(b"an older export")
    with pytest.raises(ValueError, match=r"b.episode.jsonl: event 3 \('sample'\).*q must have shape \(7,\)"):
        export_mcap(path, out)
    assert out.read_bytes() == b"an older export"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.episode.jsonl", "b.mcap"]
    with pytest.raises(ValueError, match="would overwrite the episode"):
        export_mcap(path, path)


def test_the_cli_exports_beside_the_episode_and_refuses_a_bad_file(tmp_path):
    """``ajar export`` (python -m app.cli export): the default output name, the printed counts, exit 2 on bad input."""
    episode_path = _write_episode(tmp_path / "run.episode.jsonl")
    root = Path(__file__).resolve().parent.parent
    done = subprocess.run([sys.executable, "-m", "app.cli", "export", str(episode_path)], cwd=root,
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr
    out = tmp_path / "run.mcap"
    assert done.stdout.startswith(str(out)) and "/joint_states 3" in done.stdout
    assert len(_read_mcap(out)["/joint_states"]) == 3
    bad = tmp_path / "bad.episode.jsonl"
    bad.write_text("not json\n")
    refused = subprocess.run([sys.executable, "-m", "app.cli", "export", str(bad), "--mcap", str(tmp_path / "b.mcap")],
                             cwd=root, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert refused.returncode == 2 and "bad.episode.jsonl" in refused.stderr
    assert not (tmp_path / "b.mcap").exists()
