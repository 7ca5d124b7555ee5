"""A deliberately wrong visual prior, for the benchmarks only: the test that force and kinematics correct vision.

``--prior adversarial`` replaces the vision's prediction with the part's true twist made wrong in one of the ways a
flow network is wrong on a picture that cannot tell (the variant is chosen by the trial's seed):

- ``reversed``: the true motion backwards (a door that opens into the cabinet, a slide the wrong way);
- ``other_side`` (revolute): the hinge on the opposite edge of the part, opening outward;
- ``other_type``: a hinged part given as a slide along its front toward its hinge; a sliding part (drawer or
  slide) given as a door hinged on the vertical edge of its front farther from the grasp, opening outward;
- ``turned`` (prismatic): the slide turned a quarter in the front's plane or out of it (a drawer given as a
  sliding door, a sliding door as a drawer -- the paper's own sliding-door case).

Every point's flow is that wrong twist's displacement for a step of AFFORDANCE_THETA, with a std of
``PriorOptions.network_min_std`` on every axis: as confident as the network's prediction is ever allowed to be (the
floor pipeline.perception.prior holds it to), more than the heuristic's 5 cm along its pull. Built on the simulator's
ground truth, it lives here; sim.perception registers it as the prior "adversarial" beside the pipeline's, and it
refuses where no ground truth is handed to it (a robot).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from pipeline import screw
from pipeline.estimation.factors import AFFORDANCE_THETA
from pipeline.perception.prior import AffordancePrior
from sim.articulated import Part

ADVERSARIAL = "adversarial"
"""The prior's name in sim.trial.TrialConfig.prior and the benches' --prior."""

Wrong = Literal["reversed", "other_side", "other_type", "turned"]
WRONGS: dict[str, tuple[Wrong, ...]] = {
    "revolute": ("reversed", "other_side", "other_type"),
    "prismatic": ("reversed", "other_type", "turned"),
}
"""The ways a prior is made wrong, per true joint type; trial seed s gets WRONGS[type][s % 3]."""


def wrong_for(part: Part, seed: int) -> Wrong:
    """The variant a trial with ``seed`` gets on ``part``."""
    ways = WRONGS[part.joint_type]
    return ways[seed % len(ways)]


def wrong_twist_world(
    part: Part, T_world_O: np.ndarray, points_world: np.ndarray, grasp_world: np.ndarray, wrong: Wrong
) -> np.ndarray:
    """(6,) the wrong twist (v, omega) in the world frame, unit (|omega| = 1, or |v| = 1 for a slide), opening
    positive. ``points_world`` (N, 3) [m] the clicked part's points (its extent on the front), ``grasp_world`` (3,)."""
    R = T_world_O[:3, :3]
    xi = screw.adjoint(T_world_O) @ part.twist_O()  # the truth, world frame
    n = R @ part.normal_O  # outward normal of the grasped front
    n = n / np.linalg.norm(n)
    up = np.array([0.0, 0.0, 1.0])
    lateral = np.cross(up, n)  # horizontal, in the front's plane
    if np.linalg.norm(lateral) < 0.3:  # a front facing up or down: its "lateral" is any in-plane axis
        lateral = np.cross(np.array([1.0, 0.0, 0.0]), n)
    lateral /= np.linalg.norm(lateral)
    vertical = np.cross(n, lateral)
    centre = points_world.mean(axis=0)
    if wrong == "reversed":
        return -xi
    if part.joint_type == "revolute":
        omega = xi[3:]
        q = np.cross(omega, xi[:3])  # the axis point nearest the origin: v = -omega x q  ->  q = omega x v
        to_grasp = grasp_world - q
        across = to_grasp - (to_grasp @ omega) * omega - (to_grasp @ n) * n  # from the hinge to the grasp, in the front
        across /= max(np.linalg.norm(across), 1e-9)
        if wrong == "other_side":  # mirror the hinge through the part's centre; the mirror turns the sense
            q_mirror = q - 2.0 * ((q - centre) @ across) * across
            return screw.twist_from_joint("revolute", -omega, q_mirror)
        if wrong == "other_type":  # a slide along the front toward the hinge
            return np.r_[-across, 0.0, 0.0, 0.0]
    else:
        v = xi[:3]
        if wrong == "turned":  # a drawer as a sliding door, a slide as a drawer
            if abs(v @ n) > 0.7:
                return np.r_[lateral, 0.0, 0.0, 0.0]
            return np.r_[n, 0.0, 0.0, 0.0]
        if wrong == "other_type":  # hinged on the vertical edge of the front farther from the grasp
            extent = (points_world - centre) @ lateral
            side = -1.0 if (grasp_world - centre) @ lateral > 0 else 1.0
            edge = centre + (extent.max() if side > 0 else extent.min()) * lateral
            # opening outward: the grasp moves along +n, so omega x (grasp - edge) ~ n
            omega = vertical if np.cross(vertical, grasp_world - edge) @ n > 0 else -vertical
            return screw.twist_from_joint("revolute", omega, edge)
    raise ValueError(f"no wrong variant {wrong!r} for a {part.joint_type} part; known: {WRONGS[part.joint_type]}")


def adversarial_prior(
    part: Part, T_world_O: np.ndarray, points_world: np.ndarray, grasp_world: np.ndarray, wrong: Wrong, std: float
) -> AffordancePrior:
    """The wrong twist's flow on the clicked part's points (N, 3) [m], std ``std`` [m] on every axis."""
    if not std > 0:
        raise ValueError(f"the adversarial prior's std must be > 0, got {std}")
    points_world = np.asarray(points_world, dtype=np.float64)
    xi = wrong_twist_world(part, T_world_O, points_world, np.asarray(grasp_world, dtype=np.float64), wrong)
    flow = AFFORDANCE_THETA * screw.velocity_at(xi, points_world)
    return AffordancePrior(points_world, flow, np.full_like(points_world, std))
