"""After a blocked pull: which way to pull next.

A pull that the part did not follow says only "not this way" (the paper's force factor): the part's motion at the
hand is not within ``cone`` of the blocked pull. The estimator takes the reaction force as a factor and re-solves;
when a confidently wrong prior keeps the re-solved motion pointing where the arm already pulled in vain, pulling
it again teaches nothing. Instead the next pull is the most likely one still allowed, measured by the estimate's
own covariance:

- the candidates are the re-solved estimate's motion at the hand and the six axis directions of the grasp frame B
  (out of and into the part's front, and both ways along the front's two axes): at the grasp, before anything
  moved, a hinged door, a flap and a drawer all start along the front's normal and a sliding part along the
  front, so one of the six is within a few degrees of any joint's first motion;
- a candidate within ``cone`` of a pull that was blocked is ruled out;
- the others are ranked by their angle from the estimated motion divided by the estimate's std in that direction
  (a Mahalanobis distance on the sphere of directions): where the covariance is wide the estimate may well be
  wrong, so that way is tried first -- the paper's sliding door, predicted revolute with the widest std sideways,
  is pulled sideways next. The estimate reversed comes last, at pi over the widest std.

At the grasp point the hand's velocity under a twist (v, omega) in B is v itself (B's origin is the grasp), so the
direction's covariance is the v block of the twist covariance, projected onto the directions' tangent plane. It is
the factor graph's marginal (``twist_covariance``), not the calibrated band the operator sees: the ranking is the
estimate's own view of which way it may be wrong.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.estimation.estimator import ArticulationEstimate

MIN_STD = 1e-3
"""[rad] the least angular std a direction is ranked with (a nearly hard estimate still ranks its alternatives)."""


def candidate_directions_B(estimate: ArticulationEstimate) -> list[np.ndarray]:
    """(3,) unit directions in B: the estimate's motion at the grasp (if any), then +-x, +-y, +-z of B."""
    v = np.asarray(estimate.twist[:3], dtype=np.float64)
    out = [v / np.linalg.norm(v)] if np.linalg.norm(v) > 1e-9 else []
    for axis in range(3):
        for sign in (1.0, -1.0):
            out.append(sign * np.eye(3)[axis])
    return out


def direction_distance(estimate: ArticulationEstimate, u_B: np.ndarray) -> float:
    """How unlikely the motion ``u_B`` (3,) unit, in B, is at the grasp under ``estimate``: its angle from the
    estimated motion over the estimate's angular std toward it [1, Mahalanobis on the sphere]; 0 for the estimate's
    own direction, pi / (widest std) for its reverse."""
    v = np.asarray(estimate.twist[:3], dtype=np.float64)
    speed = float(np.linalg.norm(v))
    if speed < 1e-9:  # the grasp on the estimated axis: nothing to rank by but the angle (all equally unknown)
        return 0.0
    v_hat = v / speed
    tangent = np.eye(3) - np.outer(v_hat, v_hat)
    cov = tangent @ np.asarray(estimate.twist_covariance)[:3, :3] @ tangent / speed**2  # (3, 3) [rad^2]
    angle = math.acos(float(np.clip(u_B @ v_hat, -1.0, 1.0)))
    if angle < 1e-9:
        return 0.0
    toward = tangent @ u_B
    if np.linalg.norm(toward) < 1e-6:  # the reverse: the widest way round
        std = math.sqrt(max(float(np.linalg.eigvalsh(cov)[-1]), 0.0))
    else:
        toward /= np.linalg.norm(toward)
        std = math.sqrt(max(float(toward @ cov @ toward), 0.0))
    return angle / max(std, MIN_STD)


def next_pull_direction(
    estimate: ArticulationEstimate, blocked_world: list[np.ndarray], cone_deg: float = 45.0
) -> np.ndarray | None:
    """The next direction (3,) unit, world frame, to pull the grasp point along, or None if every candidate lies
    within ``cone_deg`` [deg] of a blocked pull. ``blocked_world``: the unit directions (3,), world frame, of the
    pulls the part did not follow. The first candidate is the estimate's own motion, so while it is not ruled out
    the arm follows the estimate as before."""
    if not 0.0 < cone_deg < 90.0:
        raise ValueError(f"cone_deg must be in (0, 90), got {cone_deg}")
    R_world_B = np.asarray(estimate.T_world_base)[:3, :3]
    cos_cone = math.cos(math.radians(cone_deg))
    blocked = [np.asarray(d, dtype=np.float64) / np.linalg.norm(d) for d in blocked_world if np.linalg.norm(d) > 0]
    best, best_distance = None, math.inf
    for u_B in candidate_directions_B(estimate):
        u_world = R_world_B @ u_B
        if any(float(u_world @ d) > cos_cone for d in blocked):
            continue
        distance = direction_distance(estimate, u_B)
        if distance < best_distance - 1e-9:
            best, best_distance = u_world, distance
    return best
