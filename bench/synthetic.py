"""Synthetic joints with known ground truth: noisy end-effector trajectories and flow predictions.

Used by the estimator benchmark (the paper's hand-guiding replica) and by the estimator tests. Everything random
takes a ``numpy.random.Generator``; the same seed gives the same data.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline import screw
from pipeline.control.motion import grasp_frame

FLOW_THETA = 0.05  # [rad or m] the flow label step (docs/architecture.md)


@dataclass(frozen=True)
class SyntheticJoint:
    """A ground-truth joint seen from a grasp frame B."""

    T_world_base: np.ndarray
    """(4, 4) the grasp frame B at theta = 0."""
    twist_B: np.ndarray
    """(6,) normalised twist (v, omega) in B, opening direction."""
    name: str = ""

    @property
    def joint_type(self) -> str:
        return "prismatic" if not self.twist_B[3:].any() else "revolute"

    @property
    def axis_direction_world(self) -> np.ndarray:
        d = self.twist_B[:3] if self.joint_type == "prismatic" else self.twist_B[3:]
        return self.T_world_base[:3, :3] @ d

    @property
    def axis_point_world(self) -> np.ndarray:
        p = screw.joint_from_twist(self.twist_B).axis_point
        return self.T_world_base[:3, :3] @ p + self.T_world_base[:3, 3]

    def T_world_ee(self, theta: float) -> np.ndarray:
        """(4, 4) true pose of the grasped part after a motion theta."""
        return self.T_world_base @ screw.exp(self.twist_B, theta)

    def contact_points_B(self, thetas: np.ndarray) -> np.ndarray:
        """(M, 3) true grasp-point positions in B along the trajectory."""
        return screw.exp_batch(np.outer(thetas, self.twist_B))[:, :3, 3]

    def measurements(
        self,
        thetas: np.ndarray,
        rng: np.random.Generator,
        sigma_trans: float = 3e-4,
        sigma_rot: float = np.deg2rad(0.1),
    ) -> list[np.ndarray]:
        """Noisy end-effector poses (4, 4) at each theta: T exp(noise), noise per axis sigma [m] and [rad]."""
        out = []
        for th in thetas:
            noise = np.concatenate([rng.normal(0, sigma_trans, 3), rng.normal(0, sigma_rot, 3)])
            out.append(self.T_world_ee(th) @ screw.exp(noise))
        return out

    def flow(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) true flow labels in world axes for world points on the moving part."""
        R, t = self.T_world_base[:3, :3], self.T_world_base[:3, 3]
        p_B = (points_world - t) @ R
        E = screw.exp(self.twist_B, FLOW_THETA)
        return (p_B @ E[:3, :3].T + E[:3, 3] - p_B) @ R.T


def joint_in_world(T_world_base: np.ndarray, joint_type: str, axis_world, point_world=None, name="") -> SyntheticJoint:
    """A joint given in world coordinates, expressed in the grasp frame."""
    R, t = T_world_base[:3, :3], T_world_base[:3, 3]
    axis_B = R.T @ np.asarray(axis_world, float)
    point_B = None if point_world is None else R.T @ (np.asarray(point_world, float) - t)
    return SyntheticJoint(T_world_base, screw.twist_from_joint(joint_type, axis_B, point_B), name)


def cabinet_joints() -> list[SyntheticJoint]:
    """Front panels facing the robot at x = 0.8 (robot at the origin looking along +x, its left is +y), each
    grasped at a handle and opening toward the robot: hinged left, right, top and bottom, a drawer, a sliding door."""
    handle = np.array([0.8, 0.0, 0.6])
    T = grasp_frame(handle)
    return [
        joint_in_world(T, "revolute", [0, 0, -1.0], [0.8, 0.35, 0.6], "left-hinged door"),
        joint_in_world(T, "revolute", [0, 0, 1.0], [0.8, -0.35, 0.6], "right-hinged door"),
        joint_in_world(T, "revolute", [0, 1.0, 0], [0.8, 0.0, 0.9], "top-hinged flap"),
        joint_in_world(T, "revolute", [0, -1.0, 0], [0.8, 0.0, 0.3], "bottom-hinged oven door"),
        joint_in_world(T, "prismatic", [-1.0, 0, 0], None, "drawer"),
        joint_in_world(T, "prismatic", [0, 1.0, 0], None, "sliding door"),
    ]


def random_revolute(rng: np.random.Generator, radius_range=(0.2, 0.6)) -> SyntheticJoint:
    """A hinge of any orientation with the grasp point ``radius`` away from it, grasp frame randomly oriented."""
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng.integers(2**31)).as_matrix()
    T[:3, 3] = rng.uniform([0.4, -0.4, 0.2], [0.9, 0.4, 1.0])
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    radial = np.cross(axis, rng.normal(size=3))
    radial /= np.linalg.norm(radial)
    point = T[:3, 3] + rng.uniform(*radius_range) * radial
    return joint_in_world(T, "revolute", axis, point, "random hinge")


def random_prismatic(rng: np.random.Generator) -> SyntheticJoint:
    """A slide of any direction, grasp frame randomly oriented."""
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng.integers(2**31)).as_matrix()
    T[:3, 3] = rng.uniform([0.4, -0.4, 0.2], [0.9, 0.4, 1.0])
    return joint_in_world(T, "prismatic", rng.normal(size=3), None, "random slide")


def panel_points(center_world: np.ndarray, normal_world: np.ndarray, size: float, n: int, rng) -> np.ndarray:
    """(n, 3) points on a square panel of side ``size`` [m] through ``center_world`` with the given normal."""
    normal = normal_world / np.linalg.norm(normal_world)
    u = np.cross(normal, [0.0, 0, 1]) if abs(normal[2]) < 0.9 else np.cross(normal, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    w = np.cross(normal, u)
    a, b = rng.uniform(-size / 2, size / 2, (2, n))
    return center_world + np.outer(a, u) + np.outer(b, w)
