"""From the operator's click to what a trial needs: the clicked part's pixels, a grasp point on its handle, and the
visual prior (docs/architecture.md, steps 2-3 of the data flow). The app, its headless scripted clicks and the
kiosk all go through :func:`interpret_click`, so a browser click and a scripted one take exactly the same path.

The grasp point is the clicked pixel's 3-D point when the click is on the handle (a point standing out of the
part's front toward the robot); a click on the front beside the handle grasps the nearest handle point, as an
operator pointing at a door means "open this"; on a part with no handle near the click (a drawer without a pull,
a lid, a sash) the hand takes hold where the click is (the emulated operator of the trials clicks such a part near
its free edge: sim.articulated's grasp site). Frames: world = robot base; pixels (u, v) = (column, row).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.perception.prior import (
    DEFAULT_PRIOR,
    AffordancePrior,
    PartView,
    PriorOptions,
    check_prior_name,
    height_over_front,
    part_prior,
    surface_normal,
)
from pipeline.perception.segment import (
    DEFAULT_SEGMENTER,
    SegmentationError,
    SegmentConfig,
    Segmenter,
    check_inputs,
    check_segmenter_name,
    make_segmenter,
)
from pipeline.robot_interface import RGBDFrame, backproject, pixel_point


@dataclass(frozen=True)
class ClickConfig:
    """How a click becomes a grasp and a prior."""

    prior_points: int = 500
    """The prior is subsampled to at most this many points (the estimator's affordance factors)."""
    handle_proud: float = 0.01
    """[m] a point this far out of the part's fitted front, toward the robot, is on the handle."""
    max_handle_distance: float = 0.15
    """[m] a click on the front grasps the nearest handle point within this distance of the click; a part with no
    handle that near is grasped where it was clicked."""
    segmenter: str = DEFAULT_SEGMENTER
    """The click segmenter by name (pipeline.perception.segment.SEGMENTERS): "fused" (the default: the learned one,
    pipeline/perception/weights/segment.pt, with the geometric one's edges where both find the same part),
    "network" or "geometric" (planes and edges, no weights)."""
    segment: SegmentConfig | None = None
    """The geometric segmenter's settings (None: its defaults)."""
    prior: str = DEFAULT_PRIOR
    """The visual prior by name (pipeline.perception.prior.PRIORS): "network" (the default: pipeline.perception.flow's
    prediction on the scene around the part, with its learned std) or "heuristic" (the drawer-like pull along the
    front's normal)."""
    weights: Path | None = None
    """The flow network's weights file for the "network" prior (None: the committed
    pipeline/perception/weights/flow.pt)."""
    network_min_std: float = PriorOptions.network_min_std
    """[m] floor on the network's per-point std in the prior
    (pipeline.perception.prior.PriorOptions.network_min_std)."""

    def __post_init__(self) -> None:
        check_prior_name(self.prior, "ClickConfig.prior")
        check_segmenter_name(self.segmenter, "ClickConfig.segmenter")
        if self.prior_points < 1:
            raise ValueError(f"ClickConfig.prior_points must be >= 1, got {self.prior_points}")
        for name in ("handle_proud", "max_handle_distance"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"ClickConfig.{name} must be a positive number [m], got {value}")


@dataclass(frozen=True)
class ClickedPart:
    """What one click selects."""

    click_uv: tuple[float, float]
    """[px] the click."""
    mask: np.ndarray
    """(H, W) bool the part's pixels."""
    points_world: np.ndarray
    """(M, 3) [m] the part's points."""
    normal_world: np.ndarray
    """(3,) unit outward normal of the part's front (toward the robot)."""
    grasp_world: np.ndarray
    """(3,) [m] where the hand takes hold: a point on the handle (or the clicked point of a part without one)."""
    on_handle: bool
    """The click itself was on the handle (else the nearest handle point, or the clicked point, was taken)."""
    prior: AffordancePrior
    """The visual prior on the part's points (ClickConfig.prior: the heuristic pull or the flow network)."""
    timings_ms: dict[str, float] = field(default_factory=dict)
    """[ms] wall time of each stage: "segment" (the mask and the grasp point) and "prior" (the visual prior)."""


def interpret_click(
    frame: RGBDFrame,
    click_uv: tuple[float, float],
    rng: np.random.Generator,
    config: ClickConfig | None = None,
    exclude: np.ndarray | None = None,
    toward_world: np.ndarray | None = None,
    predictor=None,
    segmenter: Segmenter | None = None,
    truth=None,
) -> ClickedPart:
    """Segment the part under ``click_uv`` in ``frame``, find the grasp point on its handle and build the prior.

    ``exclude`` (H, W) bool marks pixels that are not the scene (the robot's own); ``toward_world`` (3,) [m] is
    where the part's front faces (default: the robot's base, the world origin); ``predictor`` the flow network
    for ``config.prior == "network"`` (default: the committed weights); ``segmenter`` the click segmenter
    (pipeline.perception.segment.Segmenter; default: ``config.segmenter`` with ``config.segment`` and ``exclude``);
    ``truth`` the simulator's ground truth for a prior built on it (PriorOptions.truth; None on a robot). Raises
    SegmentationError (with a reason for the operator) when the click selects no part."""
    config = config if config is not None else ClickConfig()
    check_inputs(frame.rgb, frame.depth, frame.intrinsics, click_uv)
    if segmenter is None:
        segmenter = make_segmenter(config.segmenter, config=config.segment, exclude=exclude)
    started = time.perf_counter()
    mask = np.asarray(segmenter(frame.rgb, frame.depth, frame.intrinsics, click_uv), dtype=bool)
    points = backproject(frame, mask)
    if len(points) < 20:
        raise SegmentationError(f"the clicked part shows only {len(points)} pixels with depth: nothing to grasp")
    toward = np.zeros(3) if toward_world is None else np.asarray(toward_world, dtype=np.float64)
    normal = surface_normal(points, toward_world=toward)
    # the front is the bulk of the mask, the handle the few points proud of it, toward the viewer
    handle = points[height_over_front(points, normal) > config.handle_proud]
    u, v = int(round(click_uv[0])), int(round(click_uv[1]))
    clicked = pixel_point(frame, u, v)
    on_handle = clicked is not None and float(height_over_front(points, normal, clicked[None])[0]) > config.handle_proud
    # a click on a depth hole (say the gap around the handle) measures from the part's middle instead
    reference = (
        clicked if clicked is not None else points[np.argmin(np.linalg.norm(points - np.median(points, 0), axis=1))]
    )
    grasp = clicked if on_handle else None
    if grasp is None and len(handle):
        distance = np.linalg.norm(handle - reference, axis=1)
        if distance.min() <= config.max_handle_distance:
            grasp = handle[int(np.argmin(distance))]
    if grasp is None:  # no handle near the click (a plain front, a lid, a sash): take hold where it was clicked
        grasp = reference
    options = PriorOptions(config.prior_points, config.weights, config.network_min_std, predictor, truth)
    segmented = time.perf_counter()
    prior = part_prior(config.prior, PartView(frame, mask, points, normal, exclude, grasp), rng, options)
    timings = {"segment": 1e3 * (segmented - started), "prior": 1e3 * (time.perf_counter() - segmented)}
    return ClickedPart((float(click_uv[0]), float(click_uv[1])), mask, points, normal, grasp, bool(on_handle), prior,
                       timings)  # fmt: skip
