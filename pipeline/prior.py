"""The visual prior: where the clicked part is and how vision thinks it moves, as the estimator's affordance input.

Everything that predicts motion from vision hands the estimator an :class:`AffordancePrior` -- points on the part,
their predicted flow and its std, world frame (``ArticulationEstimator.add_affordance``). Two sources:

- :func:`heuristic_prior`: no learning -- a drawer-like pull along the outward surface normal at the click, with a
  larger std along the pull than across it. The paper reports networks predicting exactly this for doors without
  a visual cue, which is what makes the ambiguous cabinet ambiguous; it stays as the fallback.
- :func:`network_prior`: the articulation-flow network (pipeline.flow) with its learned per-point std.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.factors import AFFORDANCE_THETA


@dataclass(frozen=True)
class AffordancePrior:
    """Per-point flow prediction on the part to open, world frame."""

    points_world: np.ndarray
    """(N, 3) [m] points on the moving part."""
    flow_world: np.ndarray
    """(N, 3) [m] predicted displacement of each point for a step of AFFORDANCE_THETA along the opening motion."""
    std_world: np.ndarray
    """(N, 3) [m] std of the flow per world axis, > 0."""

    def __post_init__(self) -> None:
        for name in ("points_world", "flow_world", "std_world"):
            value = getattr(self, name)
            if value.ndim != 2 or value.shape[1] != 3 or len(value) != len(self.points_world):
                raise ValueError(f"{name} must be (N, 3) with N = {len(self.points_world)}, got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"{name} has non-finite entries")
        if len(self.points_world) == 0:
            raise ValueError("an affordance prior needs at least one point on the part")
        if np.any(self.std_world <= 0):
            raise ValueError(f"std_world must be > 0 everywhere; its minimum is {self.std_world.min()}")

    def subsample(self, n: int, rng: np.random.Generator) -> AffordancePrior:
        """At most ``n`` points, drawn without replacement."""
        if len(self.points_world) <= n:
            return self
        keep = rng.choice(len(self.points_world), n, replace=False)
        return AffordancePrior(self.points_world[keep], self.flow_world[keep], self.std_world[keep])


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


def network_prior(predictor, points_world: np.ndarray, on_part: np.ndarray, min_std: float = 1e-4) -> AffordancePrior:
    """The flow network's prediction (``predictor``: pipeline.flow.FlowPredictor) on a scene cut (N, 3) [m] with
    ``on_part`` (N,) bool (pipeline.flow.scene_points), as a prior on the part's points; std floored at ``min_std``
    [m] (the affordance factors divide by it)."""
    flow, std = predictor.predict(points_world, on_part)
    on_part = np.asarray(on_part, dtype=bool)
    return AffordancePrior(
        np.asarray(points_world, dtype=np.float64)[on_part], flow[on_part], np.maximum(std[on_part], min_std)
    )
