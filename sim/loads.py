"""What a part resists with beyond its inertia and its damping: dry friction, a return spring, a magnetic catch.

A URDF says a joint's damping and (PhysX's) friction coefficient, and nothing of the springs and latches real
furniture has: self-closing hinges, soft-close drawers, a magnet that holds a door shut until it is pulled hard
enough. A :class:`PartLoad` adds them to a part (``sim.articulated.Part.load``), in the part's opening coordinate u
(rad or m, 0 closed, positive opening), and the world applies it every physics step (:func:`apply`):

- dry (Coulomb) friction: a PhysX drive on the joint with no stiffness, a stiff damper and its force capped at
  :attr:`PartLoad.coulomb`: the solver's own, implicit, so a light part neither creeps nor chatters; the joint's
  viscous damping, which that drive then no longer carries, is applied as a joint force;
- the spring and the catch: joint forces from u (:meth:`PartLoad.holding`).

Because the load is known, so is the force a part needs at the hand (:meth:`PartLoad.needed`): what
``bench.open_range`` reports the peak force against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

STICK_DAMPING = 1e4
"""[N m s/rad or N s/m] the friction drive's damper: at the smallest force a part can be moved with it creeps at
coulomb / STICK_DAMPING (1e-4 rad/s for 1 N m)."""


@dataclass(frozen=True)
class PartLoad:
    """A part's resistance in its opening coordinate u [rad or m]; efforts are joint efforts [N m or N]."""

    coulomb: float = 0.0
    """[N m or N] dry friction against the motion, either way, at any speed (a stiff hinge, a drawer's runners)."""
    spring: float = 0.0
    """[N m/rad or N/m] a return spring's stiffness toward closed ..."""
    preload: float = 0.0
    """[N m or N] ... and its effort at closed (a door closer's, a soft-close drawer's)."""
    catch: float = 0.0
    """[N m or N] a magnetic latch: holds the closed part with this effort ..."""
    catch_travel: float = 0.005
    """[rad or m] ... falling linearly to nothing over this much opening."""

    def __post_init__(self) -> None:
        for name in ("coulomb", "spring", "preload", "catch", "catch_travel"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"PartLoad.{name} must be a finite number >= 0, got {value}")
        if self.catch > 0 and self.catch_travel <= 0:
            raise ValueError("PartLoad.catch_travel must be > 0 for a catch")

    def holding(self, u: np.ndarray | float) -> np.ndarray:
        """[N m or N] the spring's and the catch's effort toward closed at opening ``u`` (any shape): what a part at
        rest there pushes back with, friction aside."""
        u = np.maximum(np.asarray(u, dtype=np.float64), 0.0)
        spring = np.where(u > 0, self.preload + self.spring * u, 0.0) if (self.spring or self.preload) else 0.0 * u
        catch = self.catch * np.clip(1.0 - u / self.catch_travel, 0.0, 1.0) if self.catch else 0.0 * u
        return spring + catch

    def needed(self, opened: float, damping: float, speed: float, closing_speed: float) -> float:
        """[N m or N] the largest joint effort the part needs over an opening to ``opened`` [rad or m] at ``speed``
        [rad/s or m/s] and the closing back at ``closing_speed``, through a joint of viscous ``damping``: opening,
        friction, damping and what holds it shut (the catch at the start, the spring at the end); closing, friction
        and damping less the spring's help. Inertia aside (the pull starts and stops gently)."""
        u = np.linspace(0.0, max(opened, 0.0), 200)
        hold = self.holding(u)
        opening = self.coulomb + damping * speed + float(np.max(hold))
        closing = self.coulomb + damping * closing_speed - float(np.min(hold[1:] if len(u) > 1 else hold))
        return max(opening, closing, 0.0)

    @property
    def has_friction(self) -> bool:
        return self.coulomb > 0


def install(joint, damping: float, load: PartLoad | None) -> None:
    """Set part ``joint``'s drive (a SAPIEN articulation joint): the viscous ``damping`` [N m s/rad or N s/m], or,
    with dry friction, the friction drive (the damping then goes through :func:`apply`)."""
    if load is not None and load.has_friction:
        joint.set_drive_property(0.0, STICK_DAMPING, load.coulomb, "force")
    else:
        joint.set_drive_property(0.0, damping)


def joint_forces(
    qpos: np.ndarray, qvel: np.ndarray, parts: list[tuple[int, float, int, float, PartLoad]]
) -> np.ndarray:
    """(n,) [N m or N] the joint forces of the loaded parts for an articulation at ``qpos``, ``qvel`` (n,):
    ``parts`` lists (qpos index, closed q, direction +-1, viscous damping carried here or 0, load)."""
    qf = np.zeros_like(np.asarray(qpos, dtype=np.float64))
    for index, closed, direction, damping, load in parts:
        u, u_dot = direction * (qpos[index] - closed), direction * qvel[index]
        qf[index] = direction * (-float(load.holding(u)) - damping * u_dot)
    return qf


def apply(articulation, parts: list[tuple[int, float, int, float, PartLoad]]) -> None:
    """Set ``articulation``'s joint forces from its loaded ``parts`` (see :func:`joint_forces`); once a step."""
    articulation.set_qf(joint_forces(articulation.get_qpos(), articulation.get_qvel(), parts))
