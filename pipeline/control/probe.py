"""Is the hand still holding the part? A probe across the estimated motion (paper section "Implementation": the
articulation model says a held handle cannot move across it), run when the wrist force fell as in a slip."""

from __future__ import annotations

import enum

import numpy as np

from pipeline import screw
from pipeline.control.guard import GuardedRobot
from pipeline.control.motion import DifferentialIK
from pipeline.estimation.estimator import ArticulationEstimate


class _Phase(enum.Enum):
    OUT = "out"
    """The commanded hand moves across the estimated motion (stopping early once the part clearly resists)."""
    HOLD = "hold"
    """It holds there; the push back is read."""
    BACK = "back"
    """It comes back as far as it went."""


def probe_grasp(
    guard: GuardedRobot,
    ik: DifferentialIK,
    q_cmd: np.ndarray,
    T_cmd: np.ndarray,
    estimate: ArticulationEstimate,
    *,
    distance: float,
    duration: float,
    force: float,
) -> tuple[bool, float, np.ndarray]:
    """Move the commanded hand ``T_cmd`` (4, 4) ``distance`` [m] across the estimated motion (the most vertical such
    direction) over ``duration`` [s] and back, and read how hard the part resists. Going out stops as soon as it
    pushes back twice ``force`` [N] (a probe must not itself pull the fingers off a weak grip). Returns (free: it
    resisted less than ``force``, the resistance [N], the commanded joints (7,) [rad] at the end)."""
    robot, dt = guard.robot, guard.dt
    p = T_cmd[:3, 3]
    xi_world = screw.adjoint(estimate.T_world_base) @ estimate.twist
    motion = screw.velocity_at(xi_world, p)
    motion = motion / max(np.linalg.norm(motion), 1e-9)
    across = np.array([0.0, 0.0, 1.0]) - motion[2] * motion
    if np.linalg.norm(across) < 0.3:  # a vertical motion: probe along the hand's approach axis instead
        across = T_cmd[:3, 2] - (T_cmd[:3, 2] @ motion) * motion
    across /= np.linalg.norm(across)
    baseline = float(guard.read_wrench()[:3] @ across)
    n, hold = max(1, int(round(duration / dt))), max(1, int(round(0.05 / dt)))
    # out over n steps (stopping once the part clearly pushes back), held for `hold` steps (the push back is read
    # there), and back
    a, pushed_back, held_early = 0.0, [], False
    ik.start_motion(q_cmd)
    for phase, steps in ((_Phase.OUT, n), (_Phase.HOLD, hold), (_Phase.BACK, n)):
        if phase is _Phase.HOLD and held_early:
            continue
        if phase is _Phase.BACK:
            steps = int(np.ceil(a * n - 1e-9))
        for i in range(steps):
            if phase is _Phase.OUT:
                a = (i + 1) / n
            elif phase is _Phase.BACK:
                a = max(0.0, a - 1.0 / n)
            target = T_cmd.copy()
            target[:3, 3] = p + a * distance * across
            q_dot, _ = ik.step(q_cmd, target)
            q_cmd = q_cmd + q_dot * dt
            robot.command_joints(q_cmd, q_dot)
            guard.step()
            push = baseline - float(guard.read_wrench()[:3] @ across)
            if phase is _Phase.HOLD:
                pushed_back.append(push)
            if phase is _Phase.OUT and push > 2.0 * force:  # clearly held: enough
                held_early, pushed_back = True, [push]
                break
    resisted = float(np.mean(pushed_back))
    return resisted < force, resisted, q_cmd
