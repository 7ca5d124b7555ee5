"""Where the robot stands: a base placement from which the arm can follow a part's whole opening motion.

An operator parks a mobile manipulator in front of the part before clicking; in simulation the scenario does it.
:func:`reachable_placement` searches object poses (distance, lateral offset, the height of the robot's pedestal)
around a natural stance -- handle straight ahead at a comfortable distance and height -- and keeps the first from
which differential IK, kinematics only, tracks the true screw over the whole range within joint limits. The
scenario uses the ground-truth joint for this; the controller is never told it (the same holds for the paper's
simulated trials, whose floating gripper had no reach limit at all).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline import screw
from pipeline.motion import (
    ArmKinematics,
    DifferentialIK,
    IKConfig,
    MotionError,
    grasp_frame,
    pre_grasp_pose,
    track_screw,
)
from sim import objects
from sim.world import Q_READY


@dataclass(frozen=True)
class Placement:
    T_world_object: np.ndarray
    """(4, 4) pose of the object's frame O in the world (robot base)."""
    pedestal: float
    """[m] height of the robot base above the floor."""
    reachable_fraction: float
    """Share of the part's range IK could follow from here (the best candidate's if none reached the required)."""


def _T_world_object(x: float, y: float, pedestal: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.diag([-1.0, -1.0, 1.0])  # the object's front (+x of O) faces the robot
    T[:3, 3] = [x, y, -pedestal]
    return T


def reachable_fraction(
    kinematics: ArmKinematics,
    part: objects.PartSpec,
    T_world_object: np.ndarray,
    tolerance: float = 0.01,
) -> float:
    """How much of the part's range [0, 1] IK can follow: from the ready posture to the pre-grasp and grasp poses
    at the handle's centre, then along the true screw until the tool is ``tolerance`` [m] off it or a joint is at
    its limit (0 if the handle is out of reach)."""
    ik = DifferentialIK(kinematics, IKConfig(dt=1 / 30))
    handle = (T_world_object @ np.r_[part.handle_center_O + [part.handle[1][0], 0.0, 0.0], 1.0])[:3]
    approach = T_world_object[:3, :3] @ np.array([-1.0, 0.0, 0.0])
    T_grasp = grasp_frame(handle, approach)
    try:
        q = ik.solve(Q_READY, pre_grasp_pose(T_grasp, 0.1))
        q = ik.solve(q, T_grasp)
        twist_B = part.twist_in(screw.inverse_transform(T_grasp) @ T_world_object)
        speed = 0.3 if part.joint_type == "revolute" else 0.1
        qs, thetas, errors = track_screw(ik, q, T_grasp, twist_B, part.limits[1], speed)
    except MotionError:
        return 0.0
    margin = ik.config.limit_margin - 1e-3
    ok = np.all((qs > kinematics.lower + margin) & (qs < kinematics.upper - margin), axis=1)
    ok &= np.linalg.norm(errors[:, :3], axis=1) < tolerance
    first_bad = int(np.argmin(ok)) if not ok.all() else len(ok)
    return float(thetas[first_bad - 1] / part.limits[1]) if first_bad > 0 else 0.0


def reachable_placement(
    spec: objects.ObjectSpec, index: int, kinematics: ArmKinematics, required: float = 0.97
) -> Placement:
    """A placement from which part ``index`` can be opened over its whole range (see the module docstring)."""
    part = spec.parts[index]
    handle_O = part.handle_center_O
    natural_height = 0.3  # [m] handle this far above the robot's base
    distance = 0.7  # [m] handle this far in front of it
    pedestal0 = float(np.clip(handle_O[2] - natural_height, 0.0, 1.0))
    x0 = distance + handle_O[0]
    y0 = handle_O[1]  # the object is turned by pi: O's +y is the world's -y
    best = Placement(_T_world_object(x0, y0, pedestal0), pedestal0, 0.0)
    for dx, dy, dz in _search_offsets():
        pedestal = max(0.0, pedestal0 + dz)
        T = _T_world_object(x0 + dx, y0 + dy, pedestal)
        fraction = reachable_fraction(kinematics, part, T)
        if fraction >= required:
            return Placement(T, pedestal, fraction)
        if fraction > best.reachable_fraction:
            best = Placement(T, pedestal, fraction)
    return best


def _search_offsets():
    """Offsets [m] (distance, lateral, height) from the natural stance, nearest first."""
    grid = [(dx, dy, dz) for dx in (0.0, -0.1, 0.1) for dy in (0.0, -0.2, 0.2, -0.4, 0.4) for dz in (0.0, 0.2, -0.2)]
    return sorted(grid, key=lambda o: abs(o[0]) + abs(o[1]) + abs(o[2]))
