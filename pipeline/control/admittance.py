"""The admittance law: from the estimated motion at the hand and the measured wrench, the hand's velocity command.

Along the estimated motion the pull regulates its speed on the resistance -- full speed below ``pull_force``,
slowing to a halt at ``threshold`` and backing off above it, so the commanded force stays bounded. Across it, and
in rotation, the command yields to the wrench: when the estimate is wrong (a drawer-like pull on a hinged door) the
part's own constraint steers the hand onto its true path, and kinematics see that path.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HandCommand:
    velocity: np.ndarray
    """(3,) [m/s] of the hand, world frame."""
    angular_velocity: np.ndarray
    """(3,) [rad/s] world frame."""
    resistance: float
    """[N] the force against the estimated motion."""


def admittance_command(
    direction: np.ndarray,
    motion_speed: float,
    omega_per_theta: np.ndarray,
    wrench: np.ndarray,
    *,
    speed: float,
    threshold: float,
    pull_force: float,
    compliance: float,
    rot_compliance: float,
) -> HandCommand:
    """The hand's velocity command.

    ``direction`` (3,): unit direction of the estimated motion at the hand (toward opening, or closing);
    ``motion_speed`` [m per unit theta]: the hand's speed along the estimate per unit of its configuration;
    ``omega_per_theta`` (3,): the estimate's angular velocity per unit theta, oriented the same way;
    ``wrench`` (6,): the wrist wrench (force [N], torque [N m]), world frame; ``speed`` [m/s]: the set speed along
    the motion (already scaled down for the joints' speed); ``threshold`` > ``pull_force`` [N]: see the module
    docstring; ``compliance`` [m/s per N] and ``rot_compliance`` [rad/s per N m]: the admittances."""
    force = wrench[:3]
    resistance = -float(force @ direction)
    across = force + resistance * direction
    s = speed * float(np.clip((threshold - resistance) / (threshold - pull_force), -1.0, 1.0))
    velocity = s * direction + compliance * across
    angular_velocity = s / motion_speed * omega_per_theta + rot_compliance * wrench[3:]
    return HandCommand(velocity, angular_velocity, resistance)
