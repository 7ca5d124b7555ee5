"""From the operator's click to what a trial needs: the clicked part's pixels, a grasp point on its handle, and the
visual prior (DESIGN.md, steps 2-3 of the data flow). The app, its headless scripted clicks and the kiosk all go
through :func:`interpret_click`, so a browser click and a scripted one take exactly the same path.

The grasp point is the clicked pixel's 3-D point when the click is on the handle (a point standing out of the
part's front toward the robot); a click on the front beside the handle grasps the nearest handle point, as an
operator pointing at a door means "open this"; on a part with nothing standing out of its front (a drawer without
a pull, a lid) the hand takes hold where the click is. Frames: world = robot base; pixels (u, v) = (column, row).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.prior import AffordancePrior, heuristic_prior, network_prior, surface_normal
from pipeline.robot_interface import RGBDFrame, backproject
from pipeline.segment import SegmentationError, SegmentConfig, check_inputs, segment


@dataclass(frozen=True)
class ClickConfig:
    """How a click becomes a grasp and a prior."""

    prior_points: int = 500
    """The prior is subsampled to at most this many points (the estimator's affordance factors)."""
    handle_proud: float = 0.01
    """[m] a point this far out of the part's fitted front, toward the robot, is on the handle."""
    max_handle_distance: float = 0.15
    """[m] a click on the front grasps the nearest handle point only within this distance of the click."""
    segment: SegmentConfig | None = None
    """The click segmenter's settings (None: its defaults)."""
    prior: str = "heuristic"
    """"heuristic" (the drawer-like pull along the front's normal) or "network" (pipeline.flow's prediction on the
    scene around the part, with its learned std)."""
    weights: Path | None = None
    """The flow network's weights file for the "network" prior (None: the committed pipeline/weights/flow.pt)."""
    network_min_std: float = 0.02
    """[m] floor on the network's per-point std in the prior. The hundreds of per-point factors of one prediction
    share its errors (a hinge on the wrong edge is wrong at every point), so their stds -- 2.5 mm at the least --
    would make one picture outweigh the arm's measurements of how the part really moves: a confidently wrong hinge
    on a drawer jams the pull. The heuristic prior's is 2-5 cm."""

    def __post_init__(self) -> None:
        if self.prior not in ("heuristic", "network"):
            raise ValueError(f"ClickConfig.prior must be 'heuristic' or 'network', got {self.prior!r}")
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


def interpret_click(
    frame: RGBDFrame,
    click_uv: tuple[float, float],
    rng: np.random.Generator,
    config: ClickConfig | None = None,
    exclude: np.ndarray | None = None,
    toward_world: np.ndarray | None = None,
    predictor=None,
) -> ClickedPart:
    """Segment the part under ``click_uv`` in ``frame``, find the grasp point on its handle and build the prior.

    ``exclude`` (H, W) bool marks pixels that are not the scene (the robot's own); ``toward_world`` (3,) [m] is
    where the part's front faces (default: the robot's base, the world origin); ``predictor`` the flow network
    for ``config.prior == "network"`` (default: the committed weights). Raises SegmentationError (with a reason for
    the operator) when the click selects no part."""
    config = config if config is not None else ClickConfig()
    check_inputs(frame.rgb, frame.depth, frame.intrinsics, click_uv)
    mask = segment(frame.rgb, frame.depth, frame.intrinsics, click_uv, config.segment, exclude=exclude)
    points = backproject(frame, mask)
    if len(points) < 20:
        raise SegmentationError(f"the clicked part shows only {len(points)} pixels with depth: nothing to grasp")
    toward = np.zeros(3) if toward_world is None else np.asarray(toward_world, dtype=np.float64)
    normal = surface_normal(points, toward_world=toward)
    # heights out of the front plane; the front is the bulk of the mask, the handle the few points proud of it
    height = (points - np.median(points, axis=0)) @ normal
    front = np.median(height)
    handle = points[height - front > config.handle_proud]
    u, v = int(round(click_uv[0])), int(round(click_uv[1]))
    clicked = _clicked_point(frame, u, v)
    on_handle = clicked is not None and (clicked - np.median(points, axis=0)) @ normal - front > config.handle_proud
    if on_handle:
        grasp = clicked
    elif len(handle) == 0:  # a plain front (a drawer without a pull, a lid): take hold where it was clicked
        if clicked is None:
            raise SegmentationError("the click is on a depth hole of a part with no handle: click on its front")
        grasp = clicked
    else:
        # a click on a depth hole (say the gap around the handle) measures from the part's centre instead
        reference = clicked if clicked is not None else np.median(points, axis=0)
        distance = np.linalg.norm(handle - reference, axis=1)
        nearest = int(np.argmin(distance))
        if distance[nearest] > config.max_handle_distance:
            raise SegmentationError(
                f"the nearest handle is {100 * distance[nearest]:.0f} cm from the click: click on the handle"
            )
        grasp = handle[nearest]
    if config.prior == "network":
        prior = network_part_prior(frame, mask, rng, config, exclude, predictor)
    elif config.prior == "heuristic":
        prior = heuristic_prior(points, normal).subsample(config.prior_points, rng)
    else:
        raise ValueError(f"ClickConfig.prior must be 'heuristic' or 'network', got {config.prior!r}")
    return ClickedPart((float(click_uv[0]), float(click_uv[1])), mask, points, normal, grasp, bool(on_handle), prior)


def _clicked_point(frame: RGBDFrame, u: int, v: int) -> np.ndarray | None:
    """(3,) [m] the world point at pixel (u, v), or None on a depth hole."""
    if not (0 <= v < frame.depth.shape[0] and 0 <= u < frame.depth.shape[1]):
        return None
    z = float(frame.depth[v, u])
    if not np.isfinite(z) or z <= 0:
        return None
    K, T = frame.intrinsics, frame.T_world_camera
    point_camera = np.array([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z])
    return T[:3, :3] @ point_camera + T[:3, 3]


def network_part_prior(
    frame: RGBDFrame,
    part_mask: np.ndarray,
    rng: np.random.Generator,
    config: ClickConfig,
    exclude: np.ndarray | None = None,
    predictor=None,
) -> AffordancePrior:
    """The flow network's prior on the part ``part_mask`` (H, W) bool marks in ``frame``: the scene cut around it
    (pipeline.flow.scene_points; ``exclude`` (H, W) bool pixels left out, the robot's own), the prediction with its
    std floored at ``config.network_min_std``, ``config.prior_points`` of its points. ``predictor`` defaults to
    ``config.weights`` (or the committed weights)."""
    from pipeline.flow import FlowPredictor, scene_points  # torch: loaded only when the network is asked for

    if predictor is None:
        predictor = FlowPredictor() if config.weights is None else FlowPredictor(config.weights)
    seen = frame.depth > 0 if exclude is None else (frame.depth > 0) & ~exclude
    cut, on_part = scene_points(backproject(frame, seen), part_mask[seen], rng)
    return network_prior(predictor, cut, on_part, config.network_min_std).subsample(config.prior_points, rng)
