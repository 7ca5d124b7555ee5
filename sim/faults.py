"""Faults injected into the simulated cell (sim.world.World applies them; ``WorldConfig.faults``).

The paper lost 4 of its 20 real trials to a slipping gripper; these are the things that go wrong with a real robot
that the controller must survive or end cleanly on:

- **slip**: the gripper's strength is limited (``grasp_hold_force``): a pull on the handle stronger than that makes
  the fingers slide along it, and fingers that slid ``slip_release`` have lost it -- the hand comes free.
- **noise bursts**: now and then (``noise_burst_rate`` per second, each ``noise_burst_duration`` long) the encoders
  and the wrist sensor read with ``noise_burst_scale`` times their noise (a cable, a motor's EMI).
- **dropped kinematic measurements**: a share (``drop_rate``) of the joint readings never arrive: read_joints
  returns NaN for them, as a driver that missed a packet would report "no reading".
- **a locked part**: ``locked`` -- it does not move at all (a child lock, a key).
- **a part that opens part way**: ``open_limit`` -- it stops at this fraction of its range (something behind it).
- **a lost wrist sensor**: ``wrench_lost`` -- once the hand holds a handle, every wrist reading is NaN (a cable off).
- **a bump**: ``bump_force`` -- from robot time ``bump_at``, for ``bump_duration``, the wrist reads this force on top
  of the grasp's (the arm brushed something: in this simulation the arm does not collide with the object, so a
  contact outside the grasp can only come this way).

Everything is drawn from the world's seed, so a faulty trial repeats exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FaultConfig:
    """Which faults the world injects (the defaults: none)."""

    grasp_hold_force: float | None = None
    """[N] the grip's strength: above this pull the fingers slide along the handle (None: they never slip)."""
    slip_release: float = 0.015
    """[m] fingers that slid this far along the handle have lost it."""
    noise_burst_rate: float = 0.0
    """[1/s] mean rate of sensor-noise bursts (0: none)."""
    noise_burst_duration: float = 0.3
    """[s] of each burst."""
    noise_burst_scale: float = 20.0
    """A burst multiplies the encoder and wrench noise by this (a world without noise gets 1e-4 rad / 0.1 N first)."""
    drop_rate: float = 0.0
    """Share of joint readings dropped (read as NaN)."""
    locked: bool = False
    """The part cannot move."""
    open_limit: float | None = None
    """The part stops at this fraction of its range (None: its full range)."""
    part: int | None = None
    """The part ``locked`` and ``open_limit`` apply to (None: every part)."""
    wrench_lost: bool = False
    """Every wrist reading while the hand holds a handle is NaN."""
    bump_force: float = 0.0
    """[N] a force along the world's -x on the wrist from ``bump_at`` for ``bump_duration`` (0: none)."""
    bump_at: float = 0.0
    """[s] robot time the bump starts."""
    bump_duration: float = 0.2
    """[s] how long the bump lasts."""

    def __post_init__(self) -> None:
        def positive(name: str, value: float) -> None:
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"FaultConfig.{name} must be a positive finite number, got {value}")

        if self.grasp_hold_force is not None:
            positive("grasp_hold_force", self.grasp_hold_force)
        positive("slip_release", self.slip_release)
        positive("noise_burst_duration", self.noise_burst_duration)
        positive("noise_burst_scale", self.noise_burst_scale)
        if not (math.isfinite(self.noise_burst_rate) and self.noise_burst_rate >= 0):
            raise ValueError(f"FaultConfig.noise_burst_rate must be >= 0 [1/s], got {self.noise_burst_rate}")
        if not 0.0 <= self.drop_rate < 1.0:
            raise ValueError(f"FaultConfig.drop_rate must be in [0, 1), got {self.drop_rate}")
        if self.open_limit is not None and not 0.0 < self.open_limit <= 1.0:
            raise ValueError(f"FaultConfig.open_limit must be in (0, 1], got {self.open_limit}")
        if not (math.isfinite(self.bump_force) and self.bump_force >= 0):
            raise ValueError(f"FaultConfig.bump_force must be >= 0 [N], got {self.bump_force}")
        positive("bump_duration", self.bump_duration)

    def bump(self, time: float) -> np.ndarray:
        """(3,) [N] world: the bump's force on the wrist at robot ``time`` [s]."""
        if self.bump_force > 0 and self.bump_at <= time < self.bump_at + self.bump_duration:
            return np.array([-self.bump_force, 0.0, 0.0])
        return np.zeros(3)


class FaultState:
    """The faults' running state in one world: the bursts' timing, how far the fingers slid. ``rng`` is the
    world's own."""

    def __init__(self, config: FaultConfig, rng: np.random.Generator) -> None:
        self.config = config
        self._rng = rng
        self._burst_left = 0.0  # [s] of the current burst still to go
        self.slipped = 0.0
        """[m] the fingers have slid along the handle in the current grasp."""

    def step(self, dt: float) -> None:
        c = self.config
        if self._burst_left > 0:
            self._burst_left -= dt
        elif c.noise_burst_rate > 0 and self._rng.uniform() < c.noise_burst_rate * dt:
            self._burst_left = c.noise_burst_duration

    @property
    def in_burst(self) -> bool:
        return self._burst_left > 0

    def noise(self, std: float, floor: float) -> float:
        """The noise std to read with now: ``std``, or scaled up in a burst (from ``floor`` if ``std`` is 0)."""
        return max(std, floor) * self.config.noise_burst_scale if self.in_burst else std

    def drop(self) -> bool:
        """This joint reading is lost."""
        return self.config.drop_rate > 0 and self._rng.uniform() < self.config.drop_rate

    def joint_limit(self, index: int, limit: float) -> float:
        """[rad or m] the upper limit part ``index`` (full range ``limit``) really has."""
        c = self.config
        if c.part is not None and c.part != index:
            return limit
        if c.locked:
            return 0.0
        return limit if c.open_limit is None else c.open_limit * limit

    def slide(self, spring_displacement: np.ndarray, stiffness: float) -> np.ndarray | None:
        """The grasp's spring is stretched by ``spring_displacement`` (3,) [m] (anchor on the handle minus the tool
        point): if it pulls harder than the grip holds, the fingers slide -- returns the new displacement (the
        anchor moved toward the tool), else None."""
        hold = self.config.grasp_hold_force
        stretch = float(np.linalg.norm(spring_displacement))
        if hold is None or stiffness * stretch <= hold:
            return None
        keep = hold / stiffness
        self.slipped += stretch - keep
        return spring_displacement * (keep / stretch)

    def lost_hold(self) -> bool:
        """The fingers have slid off the handle."""
        return self.slipped >= self.config.slip_release


class SpringBack:
    """A part that springs back shut against the hand (a door closer engaging): a cell sink (``Cell.subscribe``)
    that, on the cell's thread between physics steps, gives part ``index`` of ``world()``'s object a joint spring
    toward its closed position, its stiffness growing ``rate`` [N m/rad, or N/m, per second of robot time] up to
    ``stiffness``. The faults above are the world's own; this one is for a test to switch on mid-run (after a
    Stop, say)."""

    def __init__(self, world, index: int = 0, rate: float = 100.0, stiffness: float = 400.0,
                 damping: float = 5.0) -> None:  # fmt: skip
        self.world, self.index, self.rate, self.stiffness, self.damping = world, index, rate, stiffness, damping
        self._start: float | None = None
        self.now = 0.0
        """[N m/rad or N/m] the spring's stiffness now."""

    def __call__(self, event) -> None:
        t = getattr(event, "time", None)  # a stream Snapshot: [s] robot time
        if not isinstance(t, float):
            return
        self._start = t if self._start is None else self._start
        world = self.world()
        joint = world.object.get_active_joints()[world.built.part_qpos_index[self.index]]
        self.now = min(self.stiffness, self.rate * (t - self._start))
        joint.set_drive_property(self.now, self.damping)
        joint.set_drive_target(float(world.built.part_closed_q[self.index]))
