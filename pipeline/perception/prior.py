"""The visual prior: where the clicked part is and how vision thinks it moves, as the estimator's affordance input.

Everything that predicts motion from vision hands the estimator an :class:`AffordancePrior` -- points on the part,
their predicted flow and its std, world frame (``ArticulationEstimator.add_affordance``). A prior is chosen by name
from :data:`PRIORS` (a new one is a function and a line there, or :func:`register_prior` from outside pipeline/);
each takes the clicked part as a :class:`PartView`. Two ship here:

- :func:`heuristic_prior`: no learning -- a drawer-like pull along the outward surface normal at the click, with a
  larger std along the pull than across it. The paper reports networks predicting exactly this for doors without
  a visual cue, which is what makes the ambiguous cabinet ambiguous; it stays as the fallback.
- :func:`network_prior`: the articulation-flow network (pipeline.perception.flow) with its learned per-point std.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.estimation.factors import AFFORDANCE_THETA
from pipeline.robot_interface import RGBDFrame, backproject


@dataclass(frozen=True)
class AffordancePrior:
    """Per-point flow prediction on the part to open, world frame."""

    points_world: np.ndarray
    """(N, 3) [m] points on the moving part."""
    flow_world: np.ndarray
    """(N, 3) [m] predicted displacement of each point for a step of AFFORDANCE_THETA along the opening motion."""
    std_world: np.ndarray
    """(N, 3) [m] std of the flow per world axis, > 0."""
    rival_flows_world: np.ndarray | None = None
    """(R, N, 3) [m] the flows of other hypotheses of the motion on the same points, likeliest first (the flow
    network's other modes; ``flow_world`` is its likeliest and ``std_world`` covers these): the estimator starts a
    solve from each. None: no rivals."""
    weights: np.ndarray | None = None
    """(R + 1,) the probabilities of ``flow_world`` and each rival (None: no rivals)."""

    def __post_init__(self) -> None:
        for name in ("points_world", "flow_world", "std_world"):
            value = getattr(self, name)
            if value.ndim != 2 or value.shape[1] != 3 or len(value) != len(self.points_world):
                raise ValueError(f"{name} must be (N, 3) with N = {len(self.points_world)}, got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"{name} has non-finite entries")
        rivals = self.rival_flows_world
        if rivals is not None:
            if rivals.ndim != 3 or rivals.shape[1:] != self.flow_world.shape or not np.all(np.isfinite(rivals)):
                raise ValueError(f"rival_flows_world must be finite (R, N, 3) with N = {len(self.points_world)}, got "
                                 f"{rivals.shape}")  # fmt: skip
            if self.weights is None or self.weights.shape != (len(rivals) + 1,):
                raise ValueError(f"weights must be ({len(rivals) + 1},): the main flow's and each rival's")
        if len(self.points_world) == 0:
            raise ValueError("an affordance prior needs at least one point on the part")
        if np.any(self.std_world <= 0):
            raise ValueError(f"std_world must be > 0 everywhere; its minimum is {self.std_world.min()}")

    def subsample(self, n: int, rng: np.random.Generator) -> AffordancePrior:
        """At most ``n`` points, drawn without replacement."""
        if len(self.points_world) <= n:
            return self
        keep = rng.choice(len(self.points_world), n, replace=False)
        rivals = None if self.rival_flows_world is None else self.rival_flows_world[:, keep]
        return AffordancePrior(self.points_world[keep], self.flow_world[keep], self.std_world[keep], rivals,
                               self.weights)  # fmt: skip


def plane_normal(points_world: np.ndarray) -> np.ndarray:
    """(3,) unit normal, either sign, of the plane best fitting ``points_world`` (N, 3), N >= 3: the least-variance
    direction through their centroid."""
    points_world = np.asarray(points_world, dtype=np.float64)
    if points_world.ndim != 2 or points_world.shape[1] != 3 or len(points_world) < 3:
        raise ValueError(f"a plane fit needs (N >= 3, 3) points, got shape {points_world.shape}")
    centred = points_world - points_world.mean(axis=0)
    return np.linalg.svd(centred, full_matrices=False)[2][-1]


def surface_normal(points_world: np.ndarray, toward_world: np.ndarray) -> np.ndarray:
    """(3,) unit normal of the plane best fitting ``points_world`` (N, 3), N >= 3, oriented toward the point
    ``toward_world`` (3,) (the camera or the robot: a closed part faces whoever sees it)."""
    normal = plane_normal(points_world)
    if normal @ (np.asarray(toward_world, dtype=np.float64) - np.mean(points_world, axis=0)) < 0:
        normal = -normal
    return normal


def height_over_front(points_world: np.ndarray, normal_world: np.ndarray, at_world: np.ndarray | None = None):
    """[m] the signed height along ``normal_world`` (3,) over the front: the plane through the bulk of
    ``points_world`` (M, 3) (their median height), of those points (M,), or of the points ``at_world`` (K, 3) -- a
    handle or knob stands proud of its front. The one definition of "proud of the front": the click's handle finder
    (pipeline.perception.click, toward the viewer, ``ClickConfig.handle_proud``) and the flow network's input sampling
    (pipeline.perception.flow.proud_of_plane, either side) threshold it; the geometric segmenter measures the same
    in the image, per pixel, from its plane fit (pipeline.perception.segment)."""
    normal = np.asarray(normal_world, dtype=np.float64)
    heights = np.asarray(points_world, dtype=np.float64) @ normal
    front = np.median(heights)
    return (heights if at_world is None else np.asarray(at_world, dtype=np.float64) @ normal) - front


def heuristic_prior(
    points_world: np.ndarray,
    normal_world: np.ndarray,
    std_along: float = 0.05,
    std_across: float = 0.02,
) -> AffordancePrior:
    """A drawer-like pull along the outward normal (3,) for every point (N, 3): flow = AFFORDANCE_THETA * n
    (a unit pull), std ``std_along`` [m] along n and ``std_across`` [m] across it, resolved per world axis."""
    points_world = np.asarray(points_world, dtype=np.float64)
    n = np.asarray(normal_world, dtype=np.float64)
    if n.shape != (3,) or not np.isfinite(n).all() or np.linalg.norm(n) < 1e-9:
        raise ValueError(f"normal_world must be a finite non-zero (3,) vector, got {normal_world!r}")
    n = n / np.linalg.norm(n)
    flow = np.tile(AFFORDANCE_THETA * n, (len(points_world), 1))
    std_axis = np.sqrt(std_along**2 * n**2 + std_across**2 * (1 - n**2))
    return AffordancePrior(points_world, flow, np.tile(std_axis, (len(points_world), 1)))


RIVAL_MIN_WEIGHT = 0.05
"""A flow mode less likely than this is no rival worth a start of the estimator's solve."""


def network_prior(predictor, points_world: np.ndarray, on_part: np.ndarray, min_std: float = 1e-4) -> AffordancePrior:
    """The flow network's prediction (``predictor``: pipeline.perception.flow.FlowPredictor) on a scene cut (N, 3) [m]
    with ``on_part`` (N,) bool (pipeline.perception.flow.scene_points), as a prior on the part's points: its likeliest
    mode, the std covering the other modes (FlowModes.about_likeliest) floored at ``min_std`` [m] (the affordance
    factors divide by it), and the modes at least RIVAL_MIN_WEIGHT likely as rivals."""
    on_part = np.asarray(on_part, dtype=bool)
    modes = predictor.predict_modes(points_world, on_part)
    flow, std = modes.about_likeliest()
    rivals = modes.rivals(RIVAL_MIN_WEIGHT)
    return AffordancePrior(
        np.asarray(points_world, dtype=np.float64)[on_part], flow[on_part], np.maximum(std[on_part], min_std),
        modes.flow[rivals][:, on_part] if rivals else None, modes.weight[[0, *rivals]] if rivals else None,
    )  # fmt: skip


# ------------------------------------------------------------------------------------------------ by name
@dataclass(frozen=True)
class PartView:
    """What a prior sees of the clicked part."""

    frame: RGBDFrame
    """The camera frame the click was made in."""
    mask: np.ndarray
    """(H, W) bool the part's pixels."""
    points_world: np.ndarray
    """(M, 3) [m] the part's points."""
    normal_world: np.ndarray
    """(3,) unit outward normal of the part's front (toward the robot)."""
    exclude: np.ndarray | None = None
    """(H, W) bool pixels that are not the scene (the robot's own), or None."""
    grasp_world: np.ndarray | None = None
    """(3,) [m] the grasp point the click chose on the part, or None."""


@dataclass(frozen=True)
class PriorOptions:
    """Settings every prior gets (each uses what it needs)."""

    max_points: int = 500
    """The prior is subsampled to at most this many points (the estimator's affordance factors)."""
    weights: Path | None = None
    """The flow network's weights file (None: the committed pipeline/perception/weights/flow.pt)."""
    network_min_std: float = 0.02
    """[m] floor on the network's per-point std. The hundreds of per-point factors of one prediction share its
    errors (a hinge on the wrong edge is wrong at every point), so their stds -- 2.5 mm at the least -- would make
    one picture outweigh the arm's measurements of how the part really moves: a confidently wrong hinge on a drawer
    jams the pull. The heuristic prior's is 2-5 cm."""
    predictor: object | None = None
    """A loaded pipeline.perception.flow.FlowPredictor to reuse (None: loaded from ``weights``)."""
    truth: object | None = None
    """The simulator's ground truth, for a prior built on it (sim.perception's "adversarial"); None on a robot."""


PriorMaker = Callable[[PartView, np.random.Generator, PriorOptions], AffordancePrior]


def heuristic_part_prior(view: PartView, rng: np.random.Generator, options: PriorOptions) -> AffordancePrior:
    """:func:`heuristic_prior` on the part's points, subsampled."""
    return heuristic_prior(view.points_world, view.normal_world).subsample(options.max_points, rng)


def network_part_prior(view: PartView, rng: np.random.Generator, options: PriorOptions) -> AffordancePrior:
    """The flow network's prior: the scene cut around the part (pipeline.perception.flow.scene_points; the ``exclude``d
    pixels left out), the prediction with its std floored at ``options.network_min_std``, subsampled."""
    from pipeline.perception.flow import WEIGHTS, cached_predictor, scene_points  # torch: only when asked for

    predictor = options.predictor
    if predictor is None:
        predictor = cached_predictor(WEIGHTS if options.weights is None else options.weights)
    frame = view.frame
    seen = frame.depth > 0 if view.exclude is None else (frame.depth > 0) & ~view.exclude
    cut, on_part = scene_points(backproject(frame, seen), view.mask[seen], rng)
    return network_prior(predictor, cut, on_part, options.network_min_std).subsample(options.max_points, rng)


PRIORS: dict[str, PriorMaker] = {  # adding a prior is adding a line here
    "heuristic": heuristic_part_prior,
    "network": network_part_prior,
}
"""Visual priors by name: "heuristic" (the drawer-like pull along the front's normal), "network"
(pipeline.perception.flow's prediction on the scene around the part, with its learned std)."""

DEFAULT_PRIOR = "network"
"""The prior a click runs unless told otherwise (ClickConfig, sim.trial.TrialConfig, app.server, app.cli): the
learned flow network. It became the default once ``bench.open_cabinet --prior network`` opened every cabinet door
>= 0.95, the held-out families >= 0.9 and at least as often as the heuristic, and a confidently wrong prior
(``--prior adversarial``) >= 0.9 per door, all within the force limit (docs/flow-network.md)."""


def register_prior(name: str, maker: PriorMaker) -> None:
    """Make ``maker`` available as prior ``name`` (from outside pipeline/: a benchmark's prior built on the
    simulator's ground truth)."""
    if name in PRIORS and PRIORS[name] is not maker:
        raise ValueError(f"a prior named {name!r} is already registered")
    PRIORS[name] = maker


def check_prior_name(name: str, field: str = "prior") -> str:
    """``name`` if it is a registered prior; else ValueError naming ``field`` (say "ClickConfig.prior") and the
    known ones."""
    if name not in PRIORS:
        raise ValueError(f"{field}: unknown prior {name!r}; known: {sorted(PRIORS)}")
    return name


def part_prior(name: str, view: PartView, rng: np.random.Generator, options: PriorOptions) -> AffordancePrior:
    """The prior ``name`` (:data:`PRIORS`) on the clicked part."""
    return PRIORS[check_prior_name(name)](view, rng, options)
