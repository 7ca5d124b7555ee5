"""Where the robot stands: a base placement from which the arm can follow a part's whole opening motion.

An operator parks a mobile manipulator in front of the part before clicking; in simulation the scenario does it.
:func:`reachable_placement` searches object poses (distance, lateral offset, the height of the robot's pedestal)
around a natural stance -- handle straight ahead at a comfortable distance and height -- and keeps the first from
which differential IK, kinematics only, tracks the true screw over the whole range within joint limits. The
scenario uses the ground-truth joint for this; the controller is never told it (the same holds for the paper's
simulated trials, whose floating gripper had no reach limit at all).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from pipeline import screw
from pipeline.control.controller import ControllerConfig
from pipeline.control.mobile_base import MobileBaseConfig
from pipeline.control.motion import (
    ArmKinematics,
    DifferentialIK,
    IKConfig,
    MotionError,
    follow_reachable,
    grasp_frame,
    plan_regrasp,
    pre_grasp_pose,
)
from sim.articulated import ArticulatedModel, Part
from sim.world import WorldConfig

WORKING_POSTURE = np.asarray(ControllerConfig().working_posture)
"""[rad] where the controller's approach IK starts (ControllerConfig.working_posture)."""
REGRASPS = 2
"""Times the controller may take hold of a revolute part again (ControllerConfig.max_regrasps)."""
REGRASP_STANCES = 8
"""Stances (those one grasp follows furthest) whose reach with re-grasps the search works out."""
REGRASP_ROTATIONS = tuple(np.radians([-60.0, -30.0, 0.0, 30.0, 60.0]))
"""[rad] grasp rotations about the axis the controller chooses from (ControllerConfig.regrasp_rotations)."""


@dataclass(frozen=True)
class Placement:
    T_world_object: np.ndarray
    """(4, 4) pose of the object's frame O in the world (robot base)."""
    pedestal: float
    """[m] height of the robot base above the floor."""
    reachable_fraction: float
    """Share of the part's range IK could follow from here (the best candidate's if none reached the required; nan
    where nothing was worked out: :func:`natural_placement`, :func:`mobile_layout`)."""
    base: MobileBaseConfig | None = None
    """The robot is the iiwa on this mobile base, its arm's base starting ``pedestal`` above the floor; None: fixed."""

    def world_config(self, config: WorldConfig | None = None) -> WorldConfig:
        """``config`` (default: the defaults) with the object, the robot's pedestal (or lift) and base placed here."""
        return replace(config if config is not None else WorldConfig(), T_world_object=self.T_world_object,
                       pedestal=self.pedestal, base=self.base)  # fmt: skip


def facing_yaw(part: Part) -> float:
    """[rad] the turn about the vertical that makes the part's outward face look at the robot (world -x); a face
    looking up or down (a lid) keeps O's +x toward the robot."""
    n = part.normal_O
    if np.hypot(n[0], n[1]) < 0.7:
        return float(np.pi)
    return float(np.pi - np.arctan2(n[1], n[0]))


def _T_world_object(model: ArticulatedModel, part: Part, handle_world: np.ndarray, pedestal: float,
                    elevation: float = 0.0) -> np.ndarray:  # fmt: skip
    """The object turned by facing_yaw, its lowest point ``elevation`` [m] above the floor (``pedestal`` below the
    robot's base; a wall cabinet hangs), with the part's grasp point at ``handle_world``'s x and y."""
    T = screw.exp(np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 1.0], facing_yaw(part))
    lowest = model.bounds_O[0, 2]  # O's origin need not be on the floor: the model's lowest point is
    xy = np.asarray(handle_world[:2]) - (T[:3, :3] @ part.grasp_O)[:2]
    T[:3, 3] = [xy[0], xy[1], -pedestal - lowest + elevation]
    return T


def handle_height(model: ArticulatedModel, index: int, elevation: float = 0.0) -> float:
    """[m] part ``index``'s grasp point above the floor, the object's lowest point ``elevation`` above it."""
    return float(model.parts[index].grasp_O[2] - model.bounds_O[0, 2] + elevation)


def reachable_fraction(
    kinematics: ArmKinematics,
    part: Part,
    T_world_object: np.ndarray,
    floor_z: float,
    regrasps: int = REGRASPS,
    rotations: tuple[float, ...] = REGRASP_ROTATIONS,
    overreach: float = 0.0,
    grasp_O: np.ndarray | None = None,
) -> float:
    """How much of the part's range [0, 1] IK can follow: from the ready posture to the pre-grasp and grasp poses
    at the part's grasp point, then along the true screw until the tool is 1 cm off it or a joint is at its limit
    (0 if the handle is out of reach). The floor is at ``floor_z`` [m] in the world. A revolute part may be taken
    hold of again up to ``regrasps`` times, as the controller does (:func:`pipeline.control.motion.plan_regrasp`, grasp
    turned to one of ``rotations`` [rad] about the axis). With ``overreach`` the motion is followed that share
    beyond the range too (the fraction can then exceed 1): a stance with slack. ``grasp_O`` (3,) [m]: grasp there
    instead of at the part's grasp point (another click on its handle)."""
    ik = DifferentialIK(kinematics, IKConfig(dt=1 / 30))
    handle = (T_world_object @ np.r_[part.grasp_O if grasp_O is None else grasp_O, 1.0])[:3]
    approach = -(T_world_object[:3, :3] @ part.normal_O)
    T_grasp = grasp_frame(handle, approach)
    try:
        q = ik.solve(WORKING_POSTURE, pre_grasp_pose(T_grasp, 0.1))
        q = ik.solve(q, T_grasp)
    except MotionError:
        return 0.0
    twist_world = part.twist_in(T_world_object)
    limit = part.limits[1]
    speed = 0.3 if part.joint_type == "revolute" else 0.1
    q_first = q
    floor = floor_z + FLOOR_CLEARANCE
    thetas, qs = follow_reachable(ik, q, T_grasp, twist_world, limit * (1 + overreach), speed, min_height=floor)
    theta, rotation, T_hand0 = float(thetas[-1]), 0.0, T_grasp  # T_hand0: the held grasp moved back to theta = 0
    for _ in range(regrasps if part.joint_type == "revolute" else 0):
        if theta >= limit * 0.999:
            break
        k = int(0.9 * (len(thetas) - 1))  # the controller notices the edge a little late: plan from a bit before
        theta_back = theta - thetas[-1] + thetas[k]
        T_back = screw.exp(twist_world, theta_back) @ T_hand0
        plan = plan_regrasp(
            ik, qs[k], T_back, twist_world, limit - theta_back, rotation, rotations, speed, 0.1, (q_first,), floor
        )
        if plan is None or theta_back + plan.reach <= theta + 1e-3:
            break
        rotation = plan.rotation
        T_hand0 = screw.exp(twist_world, -theta_back) @ plan.T_world_grasp
        thetas, qs = follow_reachable(
            ik, plan.q_grasp, plan.T_world_grasp, twist_world, limit - theta_back, speed, min_height=floor
        )
        theta = theta_back + float(thetas[-1])
    clear = _clear_of_the_robot(part, T_world_object, twist_world)  # at most the range: the part stops there
    return float((theta if clear >= limit else min(theta, clear)) / limit)


PRISMATIC_SLACK = 0.25
"""A drawer's stance must let kinematics follow it this share beyond its range: the controller's compliant pull
follows less far than kinematics alone (an outside 0.57 m drawer from a stance kinematics followed 98 % of the way
stopped at the workspace edge at 60 %)."""
FLOOR_CLEARANCE = 0.1
"""[m] the arm's joints and tool stay this far above the floor (the links' radius and a margin)."""
ROBOT_CLEARANCE = 0.2
"""[m] radius about the robot's base axis, from the floor to its shoulder, the moving part must stay out of (the
pedestal, links 0-2 and some margin)."""
SHOULDER_HEIGHT = 0.4
"""[m] above the robot's base: up to here the arm's column is in the way of a part swinging toward it."""


def _clear_of_the_robot(part: Part, T_world_object: np.ndarray, twist_world: np.ndarray) -> float:
    """[rad or m] how far the part can move before a point of its surface comes within ROBOT_CLEARANCE of the
    robot's base axis below SHOULDER_HEIGHT: an oven door coming down toward the robot stops against its pedestal
    whatever the arm can reach."""
    points_world = part.surface_points_O @ T_world_object[:3, :3].T + T_world_object[:3, 3]
    limit = part.limits[1]
    for theta in np.linspace(0.0, limit, int(np.ceil(limit / 0.01)) + 1):
        T = screw.exp(twist_world, theta)
        p = points_world @ T[:3, :3].T + T[:3, 3]
        low = p[:, 2] < SHOULDER_HEIGHT
        if np.any(np.hypot(p[low, 0], p[low, 1]) < ROBOT_CLEARANCE):
            return float(theta)
    return float(limit)


def natural_placement(model: ArticulatedModel, index: int, elevation: float = 0.0) -> Placement:
    """The stance an operator would take first: part ``index``'s outward face turned to the robot, its grasp point
    straight ahead 0.7 m in front of the robot's base and 0.3 m above it (reachable_fraction not worked out:
    nan); the object's lowest point ``elevation`` [m] above the floor."""
    part = model.parts[index]
    pedestal = float(np.clip(handle_height(model, index, elevation) - 0.3, 0.0, 1.0))
    T = _T_world_object(model, part, np.array([0.7, 0.0]), pedestal, elevation)
    return Placement(T, pedestal, float("nan"))


MOBILE_DISTANCE = 1.0
"""[m] a mobile robot waits with its arm's base this far from the handle (it drives the rest: control.stance)."""


def mobile_layout(model: ArticulatedModel, index: int, base: MobileBaseConfig | None = None,
                  distance: float = MOBILE_DISTANCE, elevation: float = 0.0) -> Placement:  # fmt: skip
    """The scene for the iiwa on a mobile base: part ``index``'s outward face turned to the robot, its grasp point
    straight ahead ``distance`` [m] from where the arm's base waits, the lift raising it to 0.3 m below the handle
    (within its range) so the camera, fixed in the world, sees the part as it does the fixed robot's; the object's
    lowest point ``elevation`` [m] above the floor. Nothing here knows the joint: where the robot parks to open it
    is the controller's choice, from the vision's estimate."""
    base = base if base is not None else MobileBaseConfig()
    part = model.parts[index]
    lo, hi = base.lift_range
    pedestal = float(np.clip(handle_height(model, index, elevation) - 0.3, lo + 0.03, hi - 0.03))
    T = _T_world_object(model, part, np.array([distance, 0.0]), pedestal, elevation)
    return Placement(T, pedestal, float("nan"), base)


def reachable_placement(
    model: ArticulatedModel, index: int, kinematics: ArmKinematics, required: float = 0.97, elevation: float = 0.0
) -> Placement:
    """A placement from which part ``index`` can be opened over its whole range (see the module docstring); the
    object's lowest point ``elevation`` [m] above the floor."""
    part = model.parts[index]
    slack = PRISMATIC_SLACK if part.joint_type == "prismatic" else 0.0
    natural = natural_placement(model, index, elevation)
    pedestal0 = natural.pedestal
    candidates = []
    for dx, dy, dz, yaw in _search_offsets():
        pedestal = max(0.0, pedestal0 + dz)
        T = _T_world_object(model, part, np.array([0.7 + dx, dy]), pedestal, elevation)
        if yaw:  # turn the object about the vertical through its handle: the robot stands off to one side
            T = _yaw_about(T @ np.r_[part.grasp_O, 1.0], yaw) @ T
        candidates.append((T, pedestal))
    # one grasp from each stance first (cheap), then re-grasps from the stances that got furthest with one
    best = Placement(candidates[0][0], candidates[0][1], 0.0)
    single = []
    for T, pedestal in candidates:
        if _clear_of_the_robot(part, T, part.twist_in(T)) / part.limits[1] <= best.reachable_fraction:
            continue  # the part would run into the robot before it got further than the best so far
        fraction = reachable_fraction(kinematics, part, T, -pedestal, regrasps=0, overreach=slack)
        if fraction >= required + slack:  # from the grasp point; then from the ends of the handle too
            fraction = min([fraction, *_from_clicks(kinematics, part, T, pedestal, regrasps=0, overreach=slack)])
            if fraction >= required + slack:
                return Placement(T, pedestal, min(fraction, 1.0))
        fraction = min(fraction, 1.0)
        single.append((fraction, T, pedestal))
        best = max(best, Placement(T, pedestal, fraction), key=lambda p: p.reachable_fraction)
    if part.joint_type != "revolute":
        return best
    for _, T, pedestal in sorted(single, key=lambda c: -c[0])[:REGRASP_STANCES]:
        fraction = reachable_fraction(kinematics, part, T, -pedestal)
        if fraction >= required:
            fraction = min([fraction, *_from_clicks(kinematics, part, T, pedestal)])
            if fraction >= required:
                return Placement(T, pedestal, fraction)
        best = max(best, Placement(T, pedestal, fraction), key=lambda p: p.reachable_fraction)
    return best


def _from_clicks(kinematics: ArmKinematics, part: Part, T_world_object: np.ndarray, pedestal: float, **options):
    """reachable_fraction from each end of a named handle (none otherwise): the operator may click anywhere
    along it, and a wide drawer's handle end can be 10 cm nearer the edge of the arm's workspace."""
    ends = part.click_extremes_O()[1:]
    return [reachable_fraction(kinematics, part, T_world_object, -pedestal, grasp_O=p, **options) for p in ends]


def _search_offsets():
    """Offsets (distance [m], lateral [m], height [m], yaw [rad]) from the natural stance: squarely in front,
    nearest first; then, for wide doors whose handle sweeps past the arm, standing off to one side, turned."""
    lateral = (0.0, -0.2, 0.2, -0.4, 0.4, -0.55, 0.55)
    square = [(dx, dy, dz, 0.0) for dx in (0.0, -0.1, 0.1) for dy in lateral for dz in (0.0, 0.2, -0.2)]
    turned = [
        (dx, side * 0.3, dz, -side * np.radians(40.0))
        for dx in (0.05, -0.1)
        for dz in (0.0, -0.2)
        for side in (1.0, -1.0)
    ]
    return sorted(square, key=lambda o: abs(o[0]) + abs(o[1]) + abs(o[2])) + turned


def _yaw_about(point_world: np.ndarray, yaw: float) -> np.ndarray:
    """(4, 4) rotation by ``yaw`` [rad] about the vertical line through a point (3,) or (4,) [m]."""
    T = screw.exp(np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 1.0], yaw)
    p = np.asarray(point_world, float)[:3]
    T[:3, 3] = p - T[:3, :3] @ p
    return T
