"""The camera in an episode: colour frames as JPEG at the stream's rate, depth as 16-bit PNG once a second.

Two events (pipeline.recording.episode), each with the robot time ``t`` [s] like every other::

    camera   a colour frame: jpeg (base64 of a JPEG file), width, height [px]
    depth    a depth image: png (base64 of a 16-bit one-channel PNG, depth in mm, 0 where nothing was seen), width,
             height [px], intrinsics K (3, 3) [px] at that size, T_world_camera (4, 4) (OpenCV optical frame: x
             right, y down, z forward)

Size, measured on the cabinet's drawer (``ajar open --door 2 --seed 1``: 13.6 s of robot time) with
:class:`CameraRecordConfig`'s defaults: 205 colour frames of 480 x 360 at 14.8 KB each as base64 in the file
(JPEG quality 80), 14 depth images at 47 KB: 3.7 MB of the episode's 4.9 MB, 16 MB per minute of robot time.
The budget is 20 MB a minute (docs/episodes.md).

:func:`decode_camera` and :func:`depth_points` read them back (the MCAP and Rerun exports, tests).
"""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.robot_interface import RGBDFrame, backproject

MM = 1e-3
"""[m] the depth PNG's unit."""


@dataclass(frozen=True)
class CameraRecordConfig:
    """What of the camera an episode keeps."""

    fps: float = 15.0
    """[Hz] colour frames per second of robot time (the app's stream rate, sim.cell.CellConfig.stream_fps)."""
    scale: float = 0.75
    """Colour frames at this fraction of the camera's resolution (the app's stream scale: 480 x 360)."""
    jpeg_quality: int = 80
    """OpenCV's JPEG quality, 1-100."""
    depth_period: float = 1.0
    """[s] of robot time between two depth images (at the colour frames' size: 480 x 360, 173k points a cloud)."""

    def __post_init__(self) -> None:
        checks = {"fps": self.fps > 0, "scale": 0 < self.scale <= 1, "jpeg_quality": 1 <= self.jpeg_quality <= 100,
                  "depth_period": self.depth_period > 0}  # fmt: skip
        for name, ok in checks.items():
            value = getattr(self, name)
            if not (ok and math.isfinite(value)):
                raise ValueError(f"CameraRecordConfig.{name} = {value} is out of range (see its docstring)")


def _b64(data: np.ndarray) -> str:
    return base64.b64encode(data.tobytes()).decode("ascii")


def camera_fields(rgb: np.ndarray, quality: int = 80) -> dict:
    """A ``camera`` event's fields for the colour image ``rgb`` (H, W, 3) uint8."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be an (H, W, 3) uint8 image, got {rgb.shape} {rgb.dtype}")
    ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"OpenCV could not encode a {rgb.shape} image as JPEG")
    return {"jpeg": _b64(jpeg), "width": rgb.shape[1], "height": rgb.shape[0]}


def depth_fields(depth: np.ndarray, intrinsics: np.ndarray, T_world_camera: np.ndarray) -> dict:
    """A ``depth`` event's fields for ``depth`` (H, W) [m] (0: nothing seen), its ``intrinsics`` (3, 3) [px] and
    the camera's pose (4, 4). Depth is rounded to the millimetre and capped at 65.5 m."""
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2 or np.asarray(intrinsics).shape != (3, 3) or np.asarray(T_world_camera).shape != (4, 4):
        raise ValueError(f"depth must be (H, W), intrinsics (3, 3), T_world_camera (4, 4); got {depth.shape}, "
                         f"{np.shape(intrinsics)}, {np.shape(T_world_camera)}")  # fmt: skip
    mm = np.clip(np.round(np.nan_to_num(depth, nan=0.0, posinf=0.0) / MM), 0, 65535).astype(np.uint16)
    ok, png = cv2.imencode(".png", mm)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {depth.shape} depth image as PNG")
    size = {"width": depth.shape[1], "height": depth.shape[0]}
    return {"png": _b64(png), **size, "intrinsics": np.asarray(intrinsics, float),
            "T_world_camera": np.asarray(T_world_camera, float)}  # fmt: skip


def camera_jpeg(event: dict) -> bytes:
    """The JPEG file of a ``camera`` event, as recorded."""
    return base64.b64decode(event["jpeg"])


def decode_camera(event: dict) -> np.ndarray:
    """(H, W, 3) uint8 RGB: a ``camera`` event's image."""
    bgr = cv2.imdecode(np.frombuffer(camera_jpeg(event), np.uint8), cv2.IMREAD_COLOR)
    if bgr is None or bgr.shape[:2] != (event["height"], event["width"]):
        raise ValueError(f"a camera event at t = {event.get('t')} s holds no {event['width']} x {event['height']} JPEG")
    return bgr[:, :, ::-1].copy()


def decode_depth(event: dict) -> np.ndarray:
    """(H, W) float [m]: a ``depth`` event's image (0 where nothing was seen)."""
    mm = cv2.imdecode(np.frombuffer(base64.b64decode(event["png"]), np.uint8), cv2.IMREAD_UNCHANGED)
    if mm is None or mm.dtype != np.uint16 or mm.shape != (event["height"], event["width"]):
        raise ValueError(f"a depth event at t = {event.get('t')} s holds no {event['width']} x {event['height']} "
                         "16-bit PNG")  # fmt: skip
    return mm.astype(np.float64) * MM


def depth_points(event: dict, stride: int = 1, depth: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) [m] the world points a ``depth`` event saw (its pixels with depth, row by row; every ``stride``-th
    pixel of every ``stride``-th row), back-projected as the perception does (pipeline.robot_interface.backproject).
    ``depth``: the event's image already decoded (decode_depth), not decoded again."""
    depth = (decode_depth(event) if depth is None else depth)[::stride, ::stride]
    K = np.diag([1.0 / stride, 1.0 / stride, 1.0]) @ np.asarray(event["intrinsics"], float)
    frame = RGBDFrame(rgb=np.zeros((*depth.shape, 3), np.uint8), depth=depth, intrinsics=K,
                      T_world_camera=np.asarray(event["T_world_camera"], float))  # fmt: skip
    return backproject(frame)
