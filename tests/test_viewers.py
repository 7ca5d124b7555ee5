"""The camera in the record, on the robot's clock, read back by the viewers' own readers: Rerun's MCAP and RRD
readers (rerun.chunk) decode the JPEG frames that ``ajar export`` wrote (pipeline.recording.camera,
pipeline.recording.mcap_export, app.rerun_view)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pytest
import rerun.chunk as rc

from app.rerun_view import export_rrd
from pipeline import screw
from pipeline.recording.camera import camera_fields, decode_camera, decode_depth, depth_fields, depth_points
from pipeline.recording.episode import EpisodeWriter, read_episode
from pipeline.recording.mcap_export import export_mcap

ROOT = Path(__file__).resolve().parent.parent
K = np.array([[100.0, 0.0, 40.0], [0.0, 100.0, 30.0], [0.0, 0.0, 1.0]])
T_WORLD_CAMERA = screw.exp(np.r_[0.5, 0.0, 1.0, 0.0, 0.3, 0.0], 1.0)


def _image(k: int) -> np.ndarray:
    """(60, 80, 3) a gradient with a bright square at column 10 k: frames that tell themselves apart."""
    v, u = np.mgrid[0:60, 0:80]
    rgb = np.stack([u * 3, v * 4, np.full_like(u, 90)], axis=2).astype(np.uint8)
    rgb[20:40, 10 * k : 10 * k + 20] = 255
    return rgb


def _camera_episode(path: Path) -> Path:
    with EpisodeWriter(path, label="camera test") as episode:
        for k in range(4):
            t = k / 15
            episode.write("camera", t=t, **camera_fields(_image(k)))
            if k % 2 == 0:
                depth = np.full((60, 80), 1.5)
                depth[:5] = 0.0  # nothing seen
                episode.write("depth", t=t, **depth_fields(depth, K, T_WORLD_CAMERA))
            episode.write("sample", t=t + 0.01, q=[0.1 * k] * 7, q_cmd=[0.1 * k] * 7, wrench=[1.0, 2.0, 3.0, 0, 0, 0],
                          p=[0.5, 0.0, 0.5], R_world_ee=np.eye(3))  # fmt: skip
        episode.write("end", t=0.25, success=True)
    return path


def test_camera_and_depth_round_trip_through_the_episode(tmp_path):
    episode = read_episode(_camera_episode(tmp_path / "c.episode.jsonl"))
    frames = episode.of("camera")
    assert [f["t"] for f in frames] == pytest.approx([0, 1 / 15, 2 / 15, 3 / 15])
    for k, frame in enumerate(frames):
        assert np.abs(decode_camera(frame).astype(int) - _image(k)).mean() < 3  # JPEG at quality 80
    depth = episode.of("depth")[0]
    assert decode_depth(depth)[10, 10] == pytest.approx(1.5) and decode_depth(depth)[0, 0] == 0.0
    points = depth_points(depth)
    assert points.shape == (55 * 80, 3)
    in_camera = (points - T_WORLD_CAMERA[:3, 3]) @ T_WORLD_CAMERA[:3, :3]
    assert in_camera[:, 2] == pytest.approx(1.5)  # every point 1.5 m along the optical axis


def test_a_bad_camera_image_is_a_clear_error():
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        camera_fields(np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="intrinsics"):
        depth_fields(np.zeros((4, 4)), np.eye(4), np.eye(4))


def _blobs(chunks, entity: str, time_column: str) -> tuple[list[bytes], list[int]]:
    """The EncodedImage blobs logged at ``entity`` and their times [ns] on ``time_column``."""
    blobs, times = [], []
    for chunk in chunks:
        if chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        if "EncodedImage:blob" not in batch.schema.names:
            continue
        blobs += [bytes(cell[0]) for cell in batch.column("EncodedImage:blob").to_pylist()]
        times += batch.column(time_column).cast(pa.int64()).to_pylist()
    return blobs, times


def _decode(blob: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]


def test_rerun_reads_the_mcap_images_at_the_robot_time(tmp_path):
    path = _camera_episode(tmp_path / "c.episode.jsonl")
    summary = export_mcap(path, tmp_path / "c.mcap")
    assert summary.messages["/camera/image/compressed"] == 4 and summary.messages["/camera/points"] == 2
    reader = rc.McapReader(tmp_path / "c.mcap")
    assert reader.info().duration_ns == 250_000_000  # the trial's 0.25 s of robot time
    blobs, times = _blobs(reader.stream().to_chunks(), "/camera/image/compressed", "message_log_time")
    assert len(blobs) == 4
    origin = min(times)
    assert [t - origin for t in sorted(times)] == pytest.approx([0, 66_666_667, 133_333_333, 200_000_000], abs=1)
    frames = [_decode(b) for _, b in sorted(zip(times, blobs, strict=True))]
    for k, rgb in enumerate(frames):
        assert np.abs(rgb.astype(int) - _image(k)).mean() < 3


def test_rerun_reads_back_the_rrd_export(tmp_path):
    path = _camera_episode(tmp_path / "c.episode.jsonl")
    summary = export_rrd(path, tmp_path / "c.rrd")
    assert (summary.frames, summary.duration_s) == (4, pytest.approx(0.25))
    chunks = list(rc.RrdReader(tmp_path / "c.rrd").stream().to_chunks())
    blobs, times = _blobs(chunks, "/world/camera/image", "robot")
    assert sorted(times) == pytest.approx([0, 66_666_667, 133_333_333, 200_000_000], abs=1)
    for k, (_, blob) in enumerate(sorted(zip(times, blobs, strict=True))):
        assert np.abs(_decode(blob).astype(int) - _image(k)).mean() < 3
    entities = {chunk.entity_path for chunk in chunks}
    assert {"/world/cloud", "/world/robot", "/world/hand", "/plots/force/z"} <= entities


@pytest.mark.slow
def test_a_recorded_trial_plays_at_the_speed_the_robot_moved(tmp_path):
    """The issue's case: the drawer, seed 1, recorded headless with its camera, exported as MCAP and RRD. Before,
    its 12 s of robot time exported as 3.3 s of wall time; now both files span the trial's robot time."""
    runs = tmp_path / "runs"
    command = [sys.executable, "-m", "app.cli", "open", "--door", "2", "--seed", "1", "--runs-dir", str(runs)]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    (path,) = runs.glob("*.episode.jsonl")
    episode = read_episode(path)
    duration = episode.of("result")[0]["t"]
    frames = episode.of("camera")
    assert len(frames) == pytest.approx(15 * duration, abs=2)  # the stream's rate, 15 Hz of robot time
    assert len(episode.of("depth")) == pytest.approx(duration, abs=1.5)  # once a second
    camera_bytes = sum(len(f["jpeg"]) for f in frames) + sum(len(d["png"]) for d in episode.of("depth"))
    assert camera_bytes / (duration / 60) < 20e6  # the budget: 20 MB a minute of robot time
    export = subprocess.run([sys.executable, "-m", "app.cli", "export", str(path), "--mcap", str(tmp_path / "t.mcap"),
                             "--rrd", str(tmp_path / "t.rrd")], cwd=ROOT, capture_output=True, text=True,
                            timeout=300)  # fmt: skip
    assert export.returncode == 0, export.stderr
    reader = rc.McapReader(tmp_path / "t.mcap")
    assert reader.info().duration_ns / 1e9 == pytest.approx(duration, abs=0.01)
    blobs, _ = _blobs(reader.stream().to_chunks(), "/camera/image/compressed", "message_log_time")
    assert len(blobs) == len(frames) and _decode(blobs[0]).shape == (360, 480, 3)
    blobs, times = _blobs(rc.RrdReader(tmp_path / "t.rrd").stream().to_chunks(), "/world/camera/image", "robot")
    assert len(blobs) == len(frames) and max(times) / 1e9 == pytest.approx(frames[-1]["t"], abs=1e-6)
