"""The operator app's cell live in Rerun and Foxglove (app.live_view), read back by each SDK's own reading side: a
Rerun recording read with rerun.chunk.RrdReader, and a Foxglove WebSocket client that subscribes to every channel and
decodes what it gets with the schemas the server advertised."""

from __future__ import annotations

import base64
import json
import struct
import threading
import time

import cv2
import numpy as np
import pytest

ROOT_TOPICS = {"/camera/image/compressed", "/joint_states", "/tf", "/estimate", "/estimate/axis", "/affordance"}


class FoxgloveClient(threading.Thread):
    """A Foxglove WebSocket client (the foxglove.sdk.v1 protocol): takes the channels the server advertises,
    subscribes to each, and decodes every message (protobuf by the advertised FileDescriptorSet, or JSON)."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        from websockets.sync.client import connect

        self.ws = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"])
        self.channels: dict[int, dict] = {}
        self.messages: list[tuple[str, int, object]] = []  # (topic, log time [ns], decoded message)
        self.subscribed = threading.Event()
        self._halt = threading.Event()
        self._classes: dict[int, type] = {}
        self._subscriptions: dict[int, int] = {}

    def _decoder(self, channel: dict):
        if channel["encoding"] == "json":
            return json.loads
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
        pool = descriptor_pool.DescriptorPool()
        for file in files.file:
            pool.Add(file)
        return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"])).FromString

    def run(self) -> None:
        while not self._halt.is_set():
            try:
                message = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 -- the server closed
                return
            if isinstance(message, str):
                text = json.loads(message)
                if text["op"] == "advertise":
                    new = [c for c in text["channels"] if c["id"] not in self.channels]
                    for channel in new:
                        self.channels[channel["id"]] = channel
                        self._subscriptions[len(self._subscriptions)] = channel["id"]
                    subscriptions = [{"id": k, "channelId": c} for k, c in self._subscriptions.items()
                                     if c in {n["id"] for n in new}]  # fmt: skip
                    self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
                    if {c["topic"] for c in self.channels.values()} >= ROOT_TOPICS:
                        self.subscribed.set()
            elif message[0] == 1:  # message data: subscription id (u32), log time (u64), payload
                subscription, log_time = struct.unpack_from("<IQ", message, 1)
                channel = self.channels[self._subscriptions[subscription]]
                decode = self._classes.setdefault(channel["id"], self._decoder(channel))
                self.messages.append((channel["topic"], log_time, decode(message[13:])))

    def stop(self) -> None:
        self._halt.set()
        self.join(5)
        self.ws.close()

    def on(self, topic: str) -> list:
        return [m for t, _, m in self.messages if t == topic]


@pytest.mark.slow
def test_a_trial_in_the_cell_is_seen_live_in_rerun_and_foxglove(tmp_path):
    """The cabinet's drawer clicked in an unpaced cell, watched by a Rerun file sink and a Foxglove client; its
    episode keeps the stream's camera frames on the robot's clock."""
    import rerun.chunk as rc

    from app.live_view import FoxgloveLog, LiveView, RerunOutput
    from pipeline.recording.camera import decode_camera
    from pipeline.recording.episode import read_episode
    from sim.cell import Cell, CellConfig, SceneChoice

    fox = FoxgloveLog(port=0)
    client = FoxgloveClient(fox.port)
    client.start()
    assert client.subscribed.wait(10), "the Foxglove client did not see every topic advertised"
    rrd = tmp_path / "live.rrd"
    config = CellConfig(scene=SceneChoice("cabinet", 0, 2), real_time=False, runs_dir=tmp_path / "runs")
    with Cell(config) as cell:
        view = LiveView(cell, [RerunOutput(str(rrd)), fox])
        cell.subscribe(view)
        assert cell.wait_idle(120)
        outcome = cell.run_click(handle=2)
        assert cell.wait_idle(120)
        time.sleep(0.5)
        view.close()
    client.stop()
    assert outcome.success

    (path,) = (tmp_path / "runs").glob("*.episode.jsonl")  # the cell's own record of the trial
    episode = read_episode(path)
    frames = episode.of("camera")
    duration = episode.of("result")[0]["t"]
    assert len(frames) == pytest.approx(15 * duration, rel=0.1)  # the stream's 15 Hz of robot time
    assert all(0 <= f["t"] <= duration + 0.1 for f in frames), [f["t"] for f in frames if not 0 <= f["t"] <= duration]
    assert decode_camera(frames[-1]).shape == (360, 480, 3)
    assert all("t" in e for e in episode.events[1:])  # the estimator's events too

    chunks = list(rc.RrdReader(rrd).stream().to_chunks())
    entities = {c.entity_path for c in chunks}
    assert {"/world/camera/image", "/world/cloud", "/world/robot", "/world/estimate/axis",
            "/world/estimate/band", "/world/affordance/flow", "/plots/force/z"} <= entities  # fmt: skip
    batches = [c.to_record_batch() for c in chunks if c.entity_path == "/world/camera/image"]
    blobs = [bytes(cell[0]) for b in batches if "EncodedImage:blob" in b.schema.names
             for cell in b.column("EncodedImage:blob").to_pylist()]  # fmt: skip
    assert len(blobs) > 10
    assert cv2.imdecode(np.frombuffer(blobs[-1], np.uint8), cv2.IMREAD_COLOR).shape == (360, 480, 3)

    images = client.on("/camera/image/compressed")
    assert len(images) > 10 and images[-1].format == "jpeg"
    assert cv2.imdecode(np.frombuffer(images[-1].data, np.uint8), cv2.IMREAD_COLOR).shape == (360, 480, 3)
    joints = client.on("/joint_states")[-1]
    assert [j.name for j in joints.joints][:4] == ["base_x", "base_y", "base_yaw", "base_lift"]
    assert client.on("/estimate")[-1]["joint_type"] == "prismatic"  # the drawer's
    assert client.on("/estimate/axis")[-1].entities[0].lines
    frames_tf = {t.child_frame_id for m in client.on("/tf") for t in m.transforms}
    assert {"camera", "grasp_base"} <= frames_tf
    times = [ns for topic, ns, _ in client.messages if topic == "/camera/image/compressed"]
    assert times == sorted(times) and (times[-1] - times[0]) / 1e9 > duration  # robot time, the scene's load on


class _Cell:
    """What a LiveView reads of a cell: its world (None: no scene yet), its stance, and its sinks."""

    world = None
    stance = None

    def __init__(self) -> None:
        self.sinks = []

    def subscribe(self, sink) -> None:
        self.sinks.append(sink)


def test_the_apps_flags_start_the_live_views_and_a_bad_target_is_refused(tmp_path):
    import rerun.chunk as rc

    from app.server import Args, live_view
    from pipeline.control.states import TrialState
    from sim.cell import StateChanged

    assert live_view(Args(), _Cell()) is None  # neither flag: no live view
    cell = _Cell()
    view = live_view(Args(rerun=str(tmp_path / "live.rrd"), foxglove=0), cell)
    assert cell.sinks == [view] and len(view.outputs) == 2
    view(StateChanged(TrialState.PULL))
    view.close()
    chunks = list(rc.RrdReader(tmp_path / "live.rrd").stream().to_chunks())
    logs = [c.to_record_batch() for c in chunks if c.entity_path == "/events"]
    texts = [t for b in logs if "TextLog:text" in b.schema.names for t in b.column("TextLog:text").to_pylist()]
    assert any("pull" in str(t) for t in texts), texts
    with pytest.raises(ValueError, match="give spawn, serve"):
        live_view(Args(rerun="somewhere"), _Cell())


def snapshot(t: float, rgb: np.ndarray):
    from sim.cell import CellState, Snapshot

    return Snapshot(time=t, rgb=rgb, frame=None, scale=0.75, q=np.zeros(7), part_q=np.zeros(1),
                    T_world_object=np.eye(4), wrench=np.zeros(6), state=CellState.IDLE)  # fmt: skip


class _Collect:
    def __init__(self) -> None:
        self.events = []

    def event(self, event: dict) -> None:
        self.events.append(event)


class _Broken:
    def event(self, event: dict) -> None:
        raise RuntimeError("this viewer is broken")


def test_a_failing_viewer_or_event_does_not_end_the_live_view(caplog):
    """A viewer that raises on every event, and a camera frame that cannot be encoded: both are logged once, and the
    other viewer gets every event that can be shown."""
    from app.live_view import LiveView
    from pipeline.control.states import TrialState
    from sim.cell import StateChanged

    good = _Collect()
    view = LiveView(_Cell(), [_Broken(), good])
    view(snapshot(0.1, np.zeros((4, 4), np.uint8)))  # not an (H, W, 3) image: the conversion fails
    view(snapshot(0.2, np.zeros((6, 8, 3), np.uint8)))
    view(StateChanged(TrialState.PULL))
    view.close()
    kinds = [e["event"] for e in good.events]
    assert kinds == ["start", "camera", "sample", "state"], kinds
    assert good.events[1]["t"] == pytest.approx(0.2) and good.events[1]["width"] == 8
    failures = [r for r in caplog.records if "live view" in r.getMessage()]
    assert len({r.getMessage() for r in failures}) == len(failures) >= 2  # each kind once


def test_frames_are_dropped_while_a_viewer_is_behind_and_a_state_change_never_is():
    from app.live_view import QUEUE_FRAMES, LiveView
    from pipeline.control.states import TrialState
    from sim.cell import StateChanged

    gate, good = threading.Event(), _Collect()

    class Slow(_Collect):
        def event(self, event: dict) -> None:
            gate.wait(10)  # a viewer that has stalled
            super().event(event)

    slow = Slow()
    view = LiveView(_Cell(), [slow, good])
    for k in range(3 * QUEUE_FRAMES):
        view(snapshot(0.01 * k, np.zeros((6, 8, 3), np.uint8)))  # the cell's thread never waits
    view(StateChanged(TrialState.PULL))
    assert view.dropped >= QUEUE_FRAMES
    gate.set()
    view.close()
    assert [e for e in good.events if e["event"] == "state"], "the state change was dropped"
    assert len([e for e in good.events if e["event"] == "camera"]) <= QUEUE_FRAMES + 1
