"""The small interface through which a controller sees the world -- implemented by ``sim.World``, and by a real
robot driver the same way: command joint positions, advance one control period, read encoders, wrist wrench
and the RGB-D camera, close or open the gripper.

Frames: world = the fixed robot's base (a mobile robot moves in it; its joint vector begins with the base's x, y,
yaw and lift: pipeline.control.mobile_base). ``T_world_ee`` is the tool frame; wrenches are world-frame (force
[N], torque [N m] about the tool origin) and are the reaction the grasped part exerts on the hand.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RGBDFrame:
    """One camera frame."""

    rgb: np.ndarray
    """(H, W, 3) uint8 colour."""
    depth: np.ndarray
    """(H, W) float32 [m] distance along the optical axis; 0 where nothing was hit."""
    intrinsics: np.ndarray
    """(3, 3) pinhole K: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] [px]."""
    T_world_camera: np.ndarray
    """(4, 4) optical frame in the world: x right, y down, z forward (OpenCV convention)."""
    segmentation: np.ndarray | None = None
    """(H, W) int32 ground-truth ids (simulation only; None on a real camera)."""


def backproject(frame: RGBDFrame, mask: np.ndarray | None = None) -> np.ndarray:
    """World points (M, 3) [m] of the pixels with depth > 0 (and inside ``mask`` (H, W) bool, if given),
    in row-major pixel order."""
    depth = np.asarray(frame.depth, dtype=np.float64)
    valid = depth > 0
    if mask is not None:
        if mask.shape != depth.shape:
            raise ValueError(f"mask has shape {mask.shape}, the depth image {depth.shape}")
        valid &= mask
    v, u = np.nonzero(valid)
    z = depth[v, u]
    K = frame.intrinsics
    points_camera = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    R, t = frame.T_world_camera[:3, :3], frame.T_world_camera[:3, 3]
    return points_camera @ R.T + t


def pixel_point(frame: RGBDFrame, u: int, v: int) -> np.ndarray | None:
    """(3,) [m] the world point at pixel (u, v), or None outside the image or on a depth hole."""
    if not (0 <= v < frame.depth.shape[0] and 0 <= u < frame.depth.shape[1]):
        return None
    z = float(frame.depth[v, u])
    if not np.isfinite(z) or z <= 0:
        return None
    K, T = frame.intrinsics, frame.T_world_camera
    point_camera = np.array([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z])
    return T[:3, :3] @ point_camera + T[:3, 3]


def project(frame: RGBDFrame, points_world: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) (u, v) [px] of world points (N, 3) [m] in the frame's camera (points behind it: NaN)."""
    points_world = np.asarray(points_world, dtype=np.float64)
    if points_world.ndim != 2 or points_world.shape[1] != 3:
        raise ValueError(f"points_world must be (N, 3), got {points_world.shape}")
    T = frame.T_world_camera
    points_camera = (points_world - T[:3, 3]) @ T[:3, :3]  # R^T (p - t), row-wise
    z = points_camera[:, 2]
    K = frame.intrinsics
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * points_camera[:, 0] / z + K[0, 2], K[1, 1] * points_camera[:, 1] / z + K[1, 2]], 1)
    uv[z <= 0] = np.nan
    return uv


class RobotInterface(abc.ABC):
    """What a controller may do with a robot: the same calls drive the simulation and a real arm."""

    @property
    @abc.abstractmethod
    def dt(self) -> float:
        """[s] control period: one :meth:`step`."""

    @abc.abstractmethod
    def command_joints(self, q_target: np.ndarray, qd_target: np.ndarray | None = None) -> None:
        """Set the joint-impedance target (dof,) [rad] applied from the next step on, and optionally the joint
        velocity (dof,) [rad/s] the impedance damps toward (default 0: the damping brakes any motion, which
        a controller that moves along a path should feed forward instead)."""

    @abc.abstractmethod
    def step(self) -> None:
        """Advance one control period."""

    @abc.abstractmethod
    def read_joints(self) -> np.ndarray:
        """(dof,) [rad] measured joint positions (encoders)."""

    @abc.abstractmethod
    def read_T_world_ee(self) -> np.ndarray:
        """(4, 4) tool pose from forward kinematics of the measured joints (what the kinematic factor gets)."""

    @abc.abstractmethod
    def read_wrench(self) -> np.ndarray:
        """(6,) wrist wrench (force [N], torque [N m]), world frame: what the environment exerts on the hand."""

    @abc.abstractmethod
    def read_camera(self) -> RGBDFrame:
        """The latest RGB-D frame of the fixed camera."""

    @abc.abstractmethod
    def close_gripper(self) -> bool:
        """Grasp what is between the fingers; True if something is held."""

    @abc.abstractmethod
    def open_gripper(self) -> None:
        """Release the grasp."""


class RobotDecorator(RobotInterface):
    """A robot that passes every call to ``robot``: subclass it to watch or pace what a controller does (record
    it, score it, stream it) without touching the robot or the controller. Override a method and call super()."""

    def __init__(self, robot: RobotInterface) -> None:
        self.robot = robot

    @property
    def dt(self) -> float:
        return self.robot.dt

    def command_joints(self, q_target: np.ndarray, qd_target: np.ndarray | None = None) -> None:
        self.robot.command_joints(q_target, qd_target)

    def step(self) -> None:
        self.robot.step()

    def read_joints(self) -> np.ndarray:
        return self.robot.read_joints()

    def read_T_world_ee(self) -> np.ndarray:
        return self.robot.read_T_world_ee()

    def read_wrench(self) -> np.ndarray:
        return self.robot.read_wrench()

    def read_camera(self) -> RGBDFrame:
        return self.robot.read_camera()

    def close_gripper(self) -> bool:
        return self.robot.close_gripper()

    def open_gripper(self) -> None:
        self.robot.open_gripper()
