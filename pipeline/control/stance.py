"""Where a mobile base parks before the arm reaches for the handle: chosen from the vision's estimate, never the truth.

A person opening a door stands in front of its handle, a comfortable arm's length away, a little to the side its
hinge is not on, and steps along as it swings. :func:`choose_stance` does the first part for the iiwa on its mobile
base (pipeline.control.mobile_base); the whole-body QP (pipeline.control.motion.DifferentialIK) does the stepping
along. The candidates are stances facing the clicked front at the grasp point: ``distances`` away, ``lateral`` to
either side, the lift putting the handle ``handle_above_mount`` above the arm's base. Each is checked against the
vision-only estimate of the motion (the joint's twist and the part's points from the prior), in order:

1. the footprint keeps ``clearance`` from the part wherever the estimated motion takes it over that first stretch
   (a door swinging toward the robot sweeps the floor in front of it), and stays behind the clicked front;
2. the arm alone, the base parked there, reaches the pre-grasp and grasp poses and follows the estimated motion
   ``comfort`` far (30 deg, 15 cm; the base follows the rest), starting from the working posture with its last
   joint turned to the grasp's roll (:func:`rolled_posture`; the stance carries that posture for the approach).

Candidates straight in front come first, each at every distance, then those to the side: a stance off to one side
turns the arm's shoulder, and a door on a horizontal hinge (an oven, a dishwasher) is then followed with the arm
twisted toward its limits.

The first candidate passing both wins; if none does, the clear one the arm follows furthest, else the nearest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline import screw
from pipeline.control.motion import (
    ArmKinematics,
    DifferentialIK,
    IKConfig,
    MotionError,
    follow_reachable,
    pre_grasp_pose,
)

WORKING_POSTURE = (0.0, 0.6, 0.0, -1.4, 0.0, 1.1, 0.0)
"""[rad] the iiwa's elbow up, the hand 0.6 m ahead of its base pointing down: where the approach's IK starts
(ControllerConfig.working_posture's default) and so where the stance's reach check starts too."""


@dataclass(frozen=True)
class StanceConfig:
    """How :func:`choose_stance` looks for a stance."""

    distances: tuple[float, ...] = (0.72, 0.8, 0.66)
    """[m] horizontal distances from the arm's base to the grasp point, preferred first (the fixed robot's natural
    stance is 0.7 m; from nearer, the IK from the working posture misses a handle 0.3 m above the mount)."""
    lateral: tuple[float, ...] = (0.0, 0.15, -0.15, 0.3, -0.3, 0.45, -0.45)
    """[m] offsets across the front (+: toward the side the part moves to), preferred first."""
    handle_above_mount: float = 0.3
    """[m] the grasp point this far above the arm's base, as the lift allows."""
    lift_margin: float = 0.03
    """[m] the lift stays this far inside its range (the IK keeps to its limits' margin)."""
    clearance: float = 0.08
    """[m] the footprint's distance from the part anywhere along the comfort motion, and behind the front."""
    comfort: tuple[float, float] = (0.5236, 0.15)
    """[rad, m] (revolute, prismatic) how far along the estimated motion the arm alone must follow from the stance
    (or the expected range, if less); the base follows the rest (pipeline.control.motion.DifferentialIK)."""
    sweep_steps: int = 12
    """Poses along the expected range at which the part's points are checked against the footprint."""
    speed: tuple[float, float] = (0.3, 0.1)
    """[rad/s, m/s] (revolute, prismatic) planning speed along the motion at 30 Hz (sim.placement's)."""


@dataclass(frozen=True)
class Stance:
    """Where the base parks."""

    q_base: np.ndarray
    """(base_dof,) the base's joints (x [m], y [m], yaw [rad], lift [m])."""
    reach: float
    """The share of the comfort motion the arm alone follows from here (kinematics, the estimated motion)."""
    clear: bool
    """The footprint stays clear of the part's estimated sweep."""
    candidates: int
    """Candidates looked at before this one was chosen."""
    posture: np.ndarray
    """(7,) [rad] the arm's posture to reach from here: the working posture with its last joint turned to the grasp's
    roll (:func:`rolled_posture`)."""

    def describe(self) -> str:
        x, y, yaw, lift = self.q_base
        return (f"stance x {x:+.2f} m, y {y:+.2f} m, heading {np.degrees(yaw):+.0f} deg, lift {lift:.2f} m: the arm "
                f"alone follows {100 * self.reach:.0f} % of the first stretch"
                f"{'' if self.clear else ', the footprint NOT clear of the part'}")  # fmt: skip


def rolled_posture(kinematics: ArmKinematics, q: np.ndarray, T_world_grasp: np.ndarray, margin: float = 0.1):
    """(7,) [rad] the arm's joints of ``q`` (dof,) with the last joint (the flange's roll) turned by the roll the hand
    still needs to match the grasp's (4, 4) once its approach axis has swung onto the grasp's (the shortest rotation:
    what the shoulder, elbow and wrist pitch do). The differential IK reaching from a posture whose roll is wrong
    by 90 degrees (a horizontal bar) spreads the turn over the whole arm, and the arm grasps twisted, near its
    limits before the part has moved; the roll is the last joint's job."""
    q = kinematics._check_q(q)
    R_ee = kinematics.T_world_ee(q)[:3, :3]
    z_now, z_goal, x_goal = R_ee[:, 2], T_world_grasp[:3, 2], T_world_grasp[:3, 0]
    axis = np.cross(z_now, z_goal)
    angle = float(np.arctan2(np.linalg.norm(axis), z_now @ z_goal))
    # aligned (angle 0) or opposite (pi): any axis across the approach swings it
    axis = axis / np.linalg.norm(axis) if np.linalg.norm(axis) > 1e-9 else R_ee[:, 1]
    x_swung = screw.exp(np.r_[0.0, 0.0, 0.0, axis], angle)[:3, :3] @ R_ee[:, 0]
    roll = float(np.arctan2(np.cross(x_swung, x_goal) @ z_goal, x_swung @ x_goal))
    arm = np.array(q[kinematics.base_dof :])
    lo, hi = kinematics.lower[-1] + margin, kinematics.upper[-1] - margin
    a7 = arm[-1] + roll
    a7 = a7 - 2 * np.pi if a7 > hi else a7 + 2 * np.pi if a7 < lo else a7
    arm[-1] = float(np.clip(a7, lo, hi))
    return arm


def _heading(T_world_grasp: np.ndarray, mount_xy: np.ndarray) -> np.ndarray:
    """(2,) unit: the approach seen from above -- into the front; a lid's (approach near vertical) from the arm."""
    z = T_world_grasp[:3, 2]
    if np.hypot(z[0], z[1]) > 0.3:
        return z[:2] / np.hypot(z[0], z[1])
    d = T_world_grasp[:2, 3] - mount_xy
    return d / np.linalg.norm(d) if np.linalg.norm(d) > 1e-6 else np.array([1.0, 0.0])


def _footprint_distance(corners: np.ndarray, points_xy: np.ndarray) -> float:
    """[m] the smallest distance from 2-D points (N, 2) to a convex polygon (4, 2) (0 inside)."""
    edges = np.roll(corners, -1, axis=0) - corners
    rel = points_xy[:, None, :] - corners[None]
    t = np.clip(np.einsum("nke,ke->nk", rel, edges) / np.einsum("ke,ke->k", edges, edges), 0.0, 1.0)
    nearest = corners[None] + t[..., None] * edges[None]
    outside = np.einsum("nke,ke->nk", rel, np.stack([edges[:, 1], -edges[:, 0]], 1))  # > 0 right of an edge
    inside = np.all(outside <= 0, axis=1) | np.all(outside >= 0, axis=1)
    d = np.linalg.norm(points_xy[:, None] - nearest, axis=2).min(axis=1)
    return float(np.where(inside, 0.0, d).min()) if len(d) else np.inf


def swept_points(points_world: np.ndarray, twist_world: np.ndarray, expected: float, steps: int) -> np.ndarray:
    """(steps * N, 3) [m] the part's points (N, 3) moved along the twist (6,) (v, omega) world, unit, opening positive
    at ``steps`` values of theta from 0 to ``expected`` [rad or m]."""
    out = []
    for theta in np.linspace(0.0, expected, steps):
        T = screw.exp(twist_world, theta)
        out.append(points_world @ T[:3, :3].T + T[:3, 3])
    return np.concatenate(out)


def choose_stance(
    kinematics: ArmKinematics,
    q_now: np.ndarray,
    T_world_grasp: np.ndarray,
    twist_world: np.ndarray,
    expected: float,
    part_points_world: np.ndarray | None = None,
    config: StanceConfig | None = None,
    posture: np.ndarray | None = None,
) -> Stance:
    """The stance to park at (see the module docstring). ``kinematics`` is the mobile robot's (base_dof > 0), ``q_now``
    (dof,) where it is; ``T_world_grasp`` (4, 4) the planned grasp frame (tool z into the front); ``twist_world``
    (6,) the estimated opening motion (v, omega) in the world, unit (|omega| = 1 revolute, |v| = 1 prismatic);
    ``expected`` [rad or m] how far it is expected to open; ``part_points_world`` (N, 3) [m] the part's points (the
    prior's), or None to check only the front; ``posture`` (7,) [rad] where the arm's IK starts (default
    WORKING_POSTURE)."""
    c = config if config is not None else StanceConfig()
    base = kinematics.base
    if base is None or kinematics.base_dof != 4:
        raise ValueError("choose_stance needs the mobile robot's kinematics (ArmKinematics.mobile)")
    q_now = kinematics._check_q(q_now)
    T_world_grasp = screw.check_rigid_transform(T_world_grasp, "T_world_grasp")
    twist_world = np.asarray(twist_world, dtype=np.float64)
    if twist_world.shape != (6,) or not np.all(np.isfinite(twist_world)):
        raise ValueError(f"twist_world must be a finite (6,) twist (v, omega), got {twist_world!r}")
    grasp = T_world_grasp[:3, 3]
    floor_z = kinematics.T_world_root[2, 3]
    heading = _heading(T_world_grasp, kinematics.T_world_ee(q_now)[:2, 3])
    across = np.array([-heading[1], heading[0]])
    hand_motion = screw.velocity_at(twist_world, grasp)[:2]
    side = 1.0 if hand_motion @ across >= 0 else -1.0  # "+" lateral: the way the hand goes as it opens
    lo, hi = base.lift_range
    lift = float(np.clip(grasp[2] - floor_z - c.handle_above_mount, lo + c.lift_margin, hi - c.lift_margin))
    yaw_now = q_now[2]
    yaw = float(np.arctan2(heading[1], heading[0]))
    yaw = yaw_now + (yaw - yaw_now + np.pi) % (2 * np.pi) - np.pi  # the same heading, the shortest turn
    revolute = np.linalg.norm(twist_world[3:]) > 0.5
    comfort = min(expected, c.comfort[0] if revolute else c.comfort[1])
    speed = c.speed[0] if revolute else c.speed[1]
    low_points = None
    if part_points_world is not None and len(part_points_world):
        swept = swept_points(np.asarray(part_points_world, float), twist_world, comfort, c.sweep_steps)
        low_points = swept[swept[:, 2] < floor_z + base.deck_height + c.clearance, :2]  # what the body can touch
    arm_start = np.asarray(WORKING_POSTURE if posture is None else posture, dtype=np.float64)
    # the hand's orientation does not depend on where the base stands (x, y, lift), only on its heading
    arm = rolled_posture(kinematics, np.r_[0.0, 0.0, yaw, lift, arm_start], T_world_grasp)
    ik = DifferentialIK(kinematics, IKConfig(dt=1 / 30, move_base=False))
    best, looked = None, 0
    for lateral in c.lateral:
        for distance in c.distances:
            looked += 1
            mount = grasp[:2] - distance * heading + side * lateral * across
            centre = mount - base.mount_offset * heading
            q_base = np.array([*(centre - kinematics.T_world_root[:2, 3]), yaw, lift])  # x, y: in the root's frame
            corners = base.footprint_corners(centre[0], centre[1], yaw)
            front = float(np.min((grasp[:2] - corners) @ heading))
            clear = front >= c.clearance and (low_points is None or not len(low_points)
                                              or _footprint_distance(corners, low_points) >= c.clearance)  # fmt: skip
            reach = _arm_reach(ik, kinematics, np.r_[q_base, arm], T_world_grasp, twist_world,
                               comfort, speed) if clear else 0.0  # fmt: skip
            stance = Stance(q_base, reach, clear, looked, arm)
            if clear and reach >= 0.999:
                return stance
            if best is None or (stance.clear, stance.reach) > (best.clear, best.reach):
                best = stance
    return best


def _arm_reach(ik: DifferentialIK, kin: ArmKinematics, q0: np.ndarray, T_world_grasp: np.ndarray,
               twist_world: np.ndarray, theta_max: float, speed: float) -> float:  # fmt: skip
    """The share of ``theta_max`` the arm alone (the base held at q0's) follows from the grasp (0: the grasp is out
    of its reach)."""
    try:
        q = ik.solve(q0, pre_grasp_pose(T_world_grasp, 0.1), max_steps=300)
        q = ik.solve(q, T_world_grasp, max_steps=300)
    except MotionError:
        return 0.0
    floor = kin.T_world_root[2, 3] + 0.1
    thetas, _ = follow_reachable(ik, q, T_world_grasp, twist_world, theta_max, speed, min_height=floor)
    return float(thetas[-1] / theta_max) if theta_max > 0 else 1.0


def base_move_duration(kinematics: ArmKinematics, q_from: np.ndarray, q_to: np.ndarray) -> float:
    """[s] the time a minimum-jerk move of the base from ``q_from`` to ``q_to`` (dof,) takes within the base's
    velocity and acceleration limits (a minimum-jerk profile peaks at 1.875 D / T and 5.77 D / T^2)."""
    nb = kinematics.base_dof
    distance = np.abs(np.asarray(q_to, float)[:nb] - np.asarray(q_from, float)[:nb])
    v_max, a_max = kinematics.velocity_limits[:nb], kinematics.acceleration_limits[:nb]
    return float(max(0.1, np.max(np.maximum(1.875 * distance / v_max, np.sqrt(5.774 * distance / a_max)))))


def park(robot, kinematics: ArmKinematics, q_cmd: np.ndarray, q_base: np.ndarray, posture: np.ndarray | None = None,
         on_step=None) -> np.ndarray:  # fmt: skip
    """Drive the base to ``q_base`` (base_dof,) -- and the arm, meanwhile, to ``posture`` (its 7 joints; default: it
    holds) -- on a minimum-jerk profile within the base's limits, stepping ``robot`` (a RobotInterface); ``on_step()``
    after every step. Returns the final command (dof,)."""
    q_from = kinematics._check_q(q_cmd)
    q_to = np.array(q_from)
    q_to[: kinematics.base_dof] = q_base
    if posture is not None:
        q_to = kinematics.with_arm(q_to, posture)
    duration = base_move_duration(kinematics, q_from, q_to)
    arm_speed = np.abs(q_to - q_from)[kinematics.base_dof :] * 1.875 / kinematics.velocity_limits[kinematics.base_dof :]
    duration = max(duration, float(arm_speed.max()))
    steps = max(1, int(np.ceil(duration / robot.dt)))
    for i in range(1, steps + 1):
        s = i / steps
        a, da = 10 * s**3 - 15 * s**4 + 6 * s**5, (30 * s**2 - 60 * s**3 + 30 * s**4) / duration
        robot.command_joints(q_from + a * (q_to - q_from), da * (q_to - q_from))
        robot.step()
        if on_step is not None:
            on_step()
    return q_to
