"""What the robot believes, drawn on the camera image the operator clicks: the clicked part's outline, the predicted
flow as arrows coloured by their std (green: certain, red: not), the grasp point, and the estimated hinge axis or
sliding direction with its 3-sigma bounds, projected through the camera -- the same geometry the 3-D view draws
(app.scene_view: flow_arrows, axis_lines; ViewConfig says how many arrows and how long).

The overlay is drawn into each streamed frame on the server (OpenCV), so every browser -- the operator's, a watcher's,
a kiosk screen -- sees the same picture, whatever it renders with. Geometry is projected once per click or estimate
(:meth:`ImageOverlay.set_click`, :meth:`ImageOverlay.set_estimate`); :meth:`ImageOverlay.draw` only rasterises, about a
millisecond per 480 x 360 frame. Pixels are the stream frame's (the click frame's times ``scale``).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import cv2
import numpy as np

from app.scene_view import GRASP_RGB, PRISMATIC_RGB, REVOLUTE_RGB, ViewConfig, axis_lines, flow_arrows
from pipeline.control.controller import StepRecord
from pipeline.perception.prior import AffordancePrior
from pipeline.robot_interface import RGBDFrame, project

MASK_RGB = (255, 0, 200)  # the clicked part's outline (images here are RGB)
BOUND_RGB = (170, 200, 255)


@dataclass
class _Drawing:
    """The projected geometry of one trial, in stream pixels."""

    outline: list[np.ndarray]  # contours (M, 1, 2) int32
    arrows: np.ndarray  # (A, 2, 2) float: start, end
    arrow_rgb: np.ndarray  # (A, 3) uint8
    grasp: np.ndarray | None  # (2,)
    axis: np.ndarray | None = None  # (2, 2) the estimate's segment
    bounds: np.ndarray | None = None  # (B, 2, 2) its 3-sigma segments
    axis_rgb: tuple[int, int, int] = REVOLUTE_RGB
    label: str = ""


def _segments_px(frame: RGBDFrame, segments_world: np.ndarray) -> np.ndarray:
    """(S, 2, 2) stream pixels of world segments (S, 2, 3); a segment with an end behind the camera is dropped."""
    segments_world = np.asarray(segments_world, dtype=np.float64).reshape(-1, 2, 3)
    uv = project(frame, segments_world.reshape(-1, 3)).reshape(-1, 2, 2)
    return uv[np.all(np.isfinite(uv), axis=(1, 2))]


class ImageOverlay:
    """The current trial's drawing (thread-safe: set from the app's pusher, drawn by it too)."""

    def __init__(self, config: ViewConfig | None = None) -> None:
        """``config``: how many flow arrows, how long, how long an axis -- the 3-D view's (app.scene_view)."""
        self.config = config if config is not None else ViewConfig()
        self._lock = threading.Lock()
        self._drawing: _Drawing | None = None

    @property
    def active(self) -> bool:
        return self._drawing is not None

    def clear(self) -> None:
        with self._lock:
            self._drawing = None

    def set_click(self, frame: RGBDFrame, scale: float, mask: np.ndarray, grasp_world: np.ndarray,
                  prior: AffordancePrior) -> None:  # fmt: skip
        """A new trial: ``frame`` the stream's RGB-D frame (its camera; stream pixels), ``scale`` stream over click
        frame size, ``mask`` (H, W) bool the clicked part in click-frame pixels, ``grasp_world`` (3,) [m], ``prior``
        the predicted flow on the part (world frame)."""
        c = self.config
        mask = np.asarray(mask, dtype=bool)
        if mask.ndim != 2:
            raise ValueError(f"mask must be (H, W) bool, got shape {mask.shape}")
        contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        outline = [np.round(cnt.astype(np.float64) * scale).astype(np.int32) for cnt in contours]
        segments, colours = flow_arrows(prior, c.flow_arrows, c.flow_length)
        uv = project(frame, segments.reshape(-1, 3)).reshape(-1, 2, 2)
        finite = np.all(np.isfinite(uv), axis=(1, 2))
        colours = colours[finite]
        grasp = project(frame, np.asarray(grasp_world, dtype=np.float64).reshape(1, 3))[0]
        drawing = _Drawing(outline, uv[finite], colours, grasp if np.all(np.isfinite(grasp)) else None)
        with self._lock:
            self._drawing = drawing

    def set_estimate(self, frame: RGBDFrame, record: StepRecord) -> None:
        """The newest joint estimate and its 3-sigma bounds (after :meth:`set_click`; ignored before)."""
        mean, spread = axis_lines(record, self.config.axis_length)
        axis, bounds = _segments_px(frame, mean), _segments_px(frame, spread)
        revolute = record.joint_type == "revolute"
        with self._lock:
            if self._drawing is None:
                return
            d = self._drawing
            d.axis = axis[0] if len(axis) else None
            d.bounds = bounds
            d.axis_rgb = REVOLUTE_RGB if revolute else PRISMATIC_RGB
            d.label = f"{'hinge' if revolute else 'slide'}  theta {record.theta:+.2f}{' rad' if revolute else ' m'}"

    def draw(self, rgb: np.ndarray) -> np.ndarray:
        """(h, w, 3) uint8: a copy of the stream frame ``rgb`` with the trial drawn on it (``rgb`` itself when no
        trial is drawn)."""
        with self._lock:
            d = self._drawing
            if d is None:
                return rgb
            image = np.ascontiguousarray(rgb).copy()
            aa = cv2.LINE_AA
            cv2.polylines(image, d.outline, True, MASK_RGB, 2, aa)
            for (start, end), colour in zip(d.arrows, d.arrow_rgb, strict=True):
                cv2.arrowedLine(image, tuple(np.round(start).astype(int)), tuple(np.round(end).astype(int)),
                                tuple(int(x) for x in colour), 1, aa, tipLength=0.3)  # fmt: skip
            if d.bounds is not None:
                for start, end in d.bounds:
                    cv2.line(image, _pt(start), _pt(end), BOUND_RGB, 1, aa)
            if d.axis is not None:
                cv2.line(image, _pt(d.axis[0]), _pt(d.axis[1]), (255, 255, 255), 5, aa)
                cv2.line(image, _pt(d.axis[0]), _pt(d.axis[1]), d.axis_rgb, 3, aa)
                if d.label:
                    _label(image, d.label, _pt(d.axis[1]), d.axis_rgb)
            if d.grasp is not None:
                cv2.circle(image, _pt(d.grasp), 6, (255, 255, 255), 2, aa)
                cv2.circle(image, _pt(d.grasp), 4, GRASP_RGB, -1, aa)
            return image


def _label(image: np.ndarray, text: str, at: tuple[int, int], rgb: tuple[int, int, int]) -> None:
    """``text`` on a dark box beside pixel ``at``, kept inside the image."""
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.42
    (w, h), base = cv2.getTextSize(text, font, scale, 1)
    x = int(np.clip(at[0] + 8, 0, max(image.shape[1] - w - 6, 0)))
    y = int(np.clip(at[1], h + 4, max(image.shape[0] - base - 4, h + 4)))
    cv2.rectangle(image, (x - 3, y - h - 4), (x + w + 3, y + base + 2), (25, 25, 25), -1)
    cv2.putText(image, text, (x, y), font, scale, tuple(int(c) for c in rgb), 1, cv2.LINE_AA)


def _pt(p: np.ndarray) -> tuple[int, int]:
    """A pixel for OpenCV, clipped to a range its fixed-point drawing takes (a projected far end may be huge)."""
    q = np.clip(np.round(p), -1e5, 1e5).astype(int)
    return int(q[0]), int(q[1])
