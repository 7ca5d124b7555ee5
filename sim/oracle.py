"""The oracle: open a part told its true twist (no estimation) -- the simulated-world acceptance, and a reference
for the closed-loop controller. Drives the world only through RobotInterface plus ground truth for scoring."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline import screw
from pipeline.control.motion import DifferentialIK, grasp_frame, move_to_pose, pre_grasp_pose, screw_step
from sim.world import World


@dataclass(frozen=True)
class OracleResult:
    """What one oracle opening achieved."""

    part: str
    opened_fraction: float
    """Largest joint position reached over the joint's range."""
    closed_to: float
    """[rad or m] joint position after closing again."""
    max_grasp_separation: float
    """[m] largest tool-to-handle distance while holding."""
    within_joint_limits: bool
    grasped: bool
    q_trajectory: np.ndarray
    """(T, 7) [rad] measured joints over the whole motion."""


def open_with_true_twist(
    world: World,
    index: int,
    fraction: float = 0.95,
    speed: float | None = None,
    approach_distance: float = 0.1,
    ik: DifferentialIK | None = None,
) -> OracleResult:
    """Approach the handle of part ``index``, grasp, open to ``fraction`` of its range along the true screw,
    close again, release and retreat. ``speed`` [rad/s or m/s] defaults to 0.4 rad/s or 0.1 m/s."""
    part = world.model.parts[index]
    ik = ik if ik is not None else DifferentialIK(world.kinematics)
    log: list[np.ndarray] = []
    approach = -(world.config.T_world_object[:3, :3] @ part.normal_O)  # into the part's outward face
    T_world_base = grasp_frame(world.handle_world(index), approach_world=approach)
    pre = pre_grasp_pose(T_world_base, approach_distance)

    def record() -> None:
        log.append(world.read_joints())

    q_cmd = world.read_joints()
    q_cmd = move_to_pose(world, ik, q_cmd, pre, 1.0, on_step=record)
    q_cmd = move_to_pose(world, ik, q_cmd, T_world_base, 1.0, on_step=record)
    grasped = world.close_gripper()
    separations, opened = [], 0.0
    if grasped:
        twist_B = part.twist_in(screw.inverse_transform(T_world_base) @ world.config.T_world_object)
        speed = speed if speed is not None else (0.4 if part.joint_type == "revolute" else 0.1)
        span = fraction * part.limits[1]
        step = speed * world.dt
        thetas = np.concatenate([np.arange(step, span, step), np.arange(span, -step / 2, -step)])
        ik.start_motion(q_cmd)
        previous = 0.0
        for theta in thetas:
            q_cmd, _ = screw_step(ik, q_cmd, T_world_base, twist_B, theta, (theta - previous) / world.dt)
            previous = theta
            world.command_joints(q_cmd)
            world.step()
            log.append(world.read_joints())
            separations.append(world.grasp_separation())
            opened = max(opened, float(world.part_joint_positions()[index]))
    closed_to = float(world.part_joint_positions()[index])
    world.open_gripper()
    move_to_pose(world, ik, q_cmd, pre, 0.5, on_step=record)  # retreat
    qs = np.array(log)
    kin = world.kinematics
    return OracleResult(
        part=part.name,
        opened_fraction=opened / part.limits[1],
        closed_to=closed_to,
        max_grasp_separation=max(separations) if separations else float("nan"),
        within_joint_limits=bool(np.all((qs >= kin.lower - 1e-3) & (qs <= kin.upper + 1e-3))),
        grasped=grasped,
        q_trajectory=qs,
    )
