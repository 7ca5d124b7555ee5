"""How hard the pull may push, adapted while opening: start gentle, ramp to break a catch, then follow the need.

The paper fixes the maximal force as a hyper-parameter tuned for cabinet-sized objects and names adapting it online
as future work (its Discussion). One fixed threshold is wrong at both ends: a 0.3 kg door opened at a 51 N peak (the
force trip) where a few newtons move it, and a magnetic catch or a stiff, heavy door needs more than the cabinets'
20 N. :class:`EffortSchedule` sets the admittance law's threshold (the force at which the pull stops advancing;
:func:`pipeline.control.admittance.admittance_command`) each control step, from what the part has shown:

- **before the part moves** the threshold starts at ``start`` and, while the pull presses near it with nothing
  giving, rises at ``ramp_rate`` -- up to ``explore`` (the cabinets' 20 N) when the estimate's band at the hand is
  wide (a wrong guess is refused gently, and becomes a force factor), on up to the ceiling when it is tight (the
  direction is known: what holds the part is a catch or stiction, to be broken);
- **once it moves** the threshold follows ``margin`` times the resistance measured (low-passed over ``tau``) plus
  ``slack``, never under ``floor``: a light part is pulled with a few newtons, a spring winding up raises it as it
  goes (at no more than ``follow_rate``, so a joint's stop is not followed up);
- never above the ceiling: ``ceiling`` times the trip force, and below any grip strength a slip measured.

The stiffness across the motion follows the band too (:meth:`EffortConfig.compliance_for`): compliant when the
estimate is unsure (the part's own constraint steers the hand), stiff when it is sure. The operator's force limit
stays an absolute ceiling (the guard trips at it whatever this says), and Stop still halts at once.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from pipeline import screw


@dataclass(frozen=True)
class EffortConfig:
    """The schedule's settings; forces [N] are of the grasp point, along the estimated motion."""

    start: float = 8.0
    """[N] a pull's threshold before the part has moved."""
    ramp_rate: float = 40.0
    """[N/s] before it moves: how fast the threshold rises while the pull presses near it (above ramp_near of it)."""
    ramp_near: float = 0.7
    explore: float = 20.0
    """[N] the ramp stops here when the estimate's band at the hand is wide: held here, the pull is blocked ..."""
    escalate: float = 5.0
    """[N] ... and each pull refused so far in the trial (its force factors) raises it by this much (a catch held
    against the first pull is broken by a later one)."""
    tight_band: float = math.radians(12.0)
    """[rad] the band's 3-sigma spread of the motion's direction at the hand below which the ramp goes on to the
    ceiling (the direction is known: what holds the part must be broken)."""
    ceiling: float = 0.8
    """The threshold's ceiling as a fraction of the trip force (0.8 x 51 N = 40.8 N at the default 60 N limit)."""
    margin: float = 1.5
    """Once moving: the threshold is this times the measured resistance ..."""
    slack: float = 3.0
    """[N] ... plus this ..."""
    floor: float = 6.0
    """[N] ... and never below this (the arm's own tracking of an estimate still settling pushes 2-3 N)."""
    tau: float = 0.3
    """[s] the low-pass over the measured resistance."""
    follow_rate: float = 12.0
    """[N/s] once moving, the threshold rises no faster than this (it falls at once to a lower need)."""
    learn_progress: float = 0.5
    """Once moving, the need is learnt only while the hand goes at least this share of the set speed."""
    stop_progress: float = 0.2
    """Once moving, the hand going slower than this share of the set speed ..."""
    stop_near: float = 0.6
    """... with the resistance above this share of the threshold, both over the last ..."""
    stop_time: float = 0.15
    """[s] ... this long, is the joint's stop: the motion ends there, rather than pressing on against it for the
    stall detector's half second (the mean over the window: against a stop the force chatters)."""
    compliance_range: tuple[float, float] = (0.5, 1.0)
    """The admittances (across the motion, and in rotation) are the configured ones scaled by the band's spread
    over tight_band, within this range: stiffer when the band is tight. Not above 1: the configured admittance is
    the most the contact keeps stable (at twice it a 0.2 kg door's grasp shook at +-13 N within 0.25 s)."""
    rot_compliance_range: tuple[float, float] = (0.5, 2.0)
    """The same for the admittance in rotation: a hand that must turn with a small door it pulls as a drawer (a
    10 cm door turns 0.75 rad/s at the set speed) jams it unless it yields."""

    def __post_init__(self) -> None:
        for name in (
            "start",
            "ramp_rate",
            "explore",
            "tight_band",
            "margin",
            "floor",
            "tau",
            "follow_rate",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"EffortConfig.{name} must be a finite number > 0, got {value}")
        if not 0 < self.ramp_near < 1 or not 0 < self.ceiling <= 1:
            raise ValueError("EffortConfig.ramp_near must be in (0, 1) and ceiling in (0, 1]")
        if not self.start <= self.explore:
            raise ValueError(f"EffortConfig.start ({self.start} N) must not exceed explore ({self.explore} N)")
        for name in ("compliance_range", "rot_compliance_range"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"EffortConfig.{name} must be 0 < low <= high, got {(lo, hi)}")

    def compliance_for(self, spread: float, rotation: bool = False) -> float:
        """The factor on the across-motion admittance (``rotation``: the rotational one) for a band spread
        ``spread`` [rad] at the hand."""
        lo, hi = self.rot_compliance_range if rotation else self.compliance_range
        return float(np.clip(spread / self.tight_band, lo, hi))


def direction_spread(
    twist: np.ndarray, covariance: np.ndarray, T_world_base: np.ndarray, p_world: np.ndarray, samples: int = 48
) -> float:
    """[rad] the 3-sigma spread of the estimated motion's direction at ``p_world`` (3,): the 99.7th-percentile angle
    between the direction the mean ``twist`` (6,) gives there and those of twists drawn from ``covariance``
    (6, 6) (both in the grasp frame ``T_world_base`` (4, 4)). Seeded: the same estimate gives the same spread."""
    twist, covariance = np.asarray(twist, dtype=np.float64), np.asarray(covariance, dtype=np.float64)
    if twist.shape != (6,) or covariance.shape != (6, 6):
        raise ValueError(f"direction_spread needs a (6,) twist and a (6, 6) covariance, got {twist.shape}, "
                         f"{covariance.shape}")  # fmt: skip
    adjoint = screw.adjoint(T_world_base)
    mean = screw.velocity_at(adjoint @ twist, p_world)
    norm = float(np.linalg.norm(mean))
    if norm < 1e-9 or not np.all(np.isfinite(covariance)):
        return math.pi
    rng = np.random.default_rng(0)
    values, vectors = np.linalg.eigh(0.5 * (covariance + covariance.T))
    draws = twist + (rng.standard_normal((samples, 6)) * np.sqrt(np.clip(values, 0, None))) @ vectors.T
    angles = []
    for xi in draws:
        v = screw.velocity_at(adjoint @ xi, p_world)
        n = float(np.linalg.norm(v))
        angles.append(math.pi if n < 1e-9 else math.acos(float(np.clip(v @ mean / (n * norm), -1.0, 1.0))))
    return float(np.percentile(angles, 99.7))


class EffortSchedule:
    """One motion's threshold (see the module docstring). ``cap`` [N]: the highest it may go (the ceiling, or
    lower after a slip); ``spread`` [rad]: the band's direction spread at the hand as the motion starts; ``need``
    [N]: the resistance measured in an earlier motion of this trial (None: none yet); ``moving``: the part has
    already moved."""

    def __init__(self, config: EffortConfig, *, cap: float, spread: float, need: float | None, moving: bool,
                 refused: int = 0) -> None:  # fmt: skip
        """``refused``: the pulls refused so far in the trial (each raises the ramp's end by escalate)."""
        self.config, self.cap = config, cap
        self.tight = spread <= config.tight_band
        """The band is tight: before the part moves, the ramp may go on to the cap."""
        self.ramp_to = cap if self.tight else min(cap, config.explore + config.escalate * refused)
        """[N] where the ramp stops before the part moves: held there without motion, the pull is blocked."""
        self.need = 0.0 if need is None else need
        """[N] the low-passed resistance (what the part needed to move, once it moves)."""
        start = self._target() if (moving and need is not None) else config.start
        self.threshold = float(min(cap, start))
        """[N] the threshold now."""

    def _target(self) -> float:
        c = self.config
        return float(np.clip(c.margin * self.need + c.slack, c.floor, self.cap))

    def update(self, dt: float, resistance: float, moving: bool, progress: float = 1.0) -> tuple[float, float]:
        """One control step of ``dt`` [s] with the measured ``resistance`` [N] against the motion and the hand's
        ``progress`` (its speed along the motion over the set speed, lately): the threshold and the pull force [N]
        for the admittance law. Once moving, the need is learnt only while the hand keeps going (progress above
        learn_progress): a part winding a spring up still goes at two thirds of the speed, one pressed against its
        stop does not, and the threshold must not follow a stop up."""
        c = self.config
        if not moving or progress >= c.learn_progress:  # before: what it takes for the part to give way
            self.need += (max(resistance, 0.0) - self.need) * min(1.0, dt / c.tau)
        if not moving:  # under what the threshold had reached, and keeps needing it (a heavy door's stiction)
            if resistance >= c.ramp_near * self.threshold:
                self.threshold = min(self.ramp_to, self.threshold + c.ramp_rate * dt)
        else:
            target = self._target()
            self.threshold = min(target, self.threshold + c.follow_rate * dt) if target > self.threshold else target
        return self.threshold, 0.5 * self.threshold

    def at_stop(self, resistance: float, progress: float) -> bool:
        """Whether the last stop_time looks like a stop: the hand held back (``progress`` below stop_progress) by a
        mean ``resistance`` [N] near the threshold."""
        c = self.config
        return progress < c.stop_progress and resistance > c.stop_near * self.threshold


class PullEffort:
    """One admittance motion's effort, for the controller: its :class:`EffortSchedule`, the admittances the band
    gives, and the watch on a stop (:meth:`step`). ``compliance`` [m/s per N] and ``rot_compliance`` [rad/s per N m]
    are the configured admittances; ``p_hand`` (3,) [m] where the grasp point is as the motion starts; the rest as
    :class:`EffortSchedule`'s."""

    def __init__(self, config: EffortConfig, estimate, p_hand: np.ndarray, *, cap: float, need: float | None,
                 moving: bool, refused: int, compliance: float, rot_compliance: float) -> None:  # fmt: skip
        self.config = config
        self.spread = direction_spread(estimate.twist, estimate.band_covariance, estimate.T_world_base, p_hand)
        """[rad] the band's direction spread at the hand as the motion started."""
        self.schedule = EffortSchedule(config, cap=cap, spread=self.spread, need=need, moving=moving, refused=refused)
        self.compliance_scale = config.compliance_for(self.spread)
        """The factor on the across-motion admittance (the hand yields more to the part when the band is wide)."""
        self.compliance = self.compliance_scale * compliance
        self.rot_compliance = config.compliance_for(self.spread, rotation=True) * rot_compliance
        self._recent: deque[tuple[float, np.ndarray, float]] = deque()  # (t, hand, resistance) over stop_time

    def blocked_at(self, fraction: float) -> float:
        """[N] the threshold to give a blocked-pull detector that fires above ``fraction`` of it: the ramp's end
        (the mean force at 95 % of it), not on its way there."""
        return 0.95 * self.schedule.ramp_to / fraction

    def step(self, t: float, dt: float, p_hand: np.ndarray, force: np.ndarray, direction: np.ndarray, speed: float,
             moving: bool) -> tuple[float, float, bool]:  # fmt: skip
        """One control step at robot time ``t`` [s]: the hand at ``p_hand`` (3,) [m], the wrist ``force`` (3,) [N],
        the motion's unit ``direction`` (3,), the set ``speed`` [m/s]. Returns (threshold [N], pull force [N],
        whether the last stop_time looks like the part's stop: the hand held back by a mean resistance near the
        threshold, once moving)."""
        c, recent = self.config, self._recent
        resistance = -float(force @ direction)
        recent.append((t, np.array(p_hand, dtype=float), resistance))
        while recent[-1][0] - recent[0][0] > c.stop_time:
            recent.popleft()
        span = recent[-1][0] - recent[0][0]
        progress = float((recent[-1][1] - recent[0][1]) @ direction) / (span * speed) if span > 0 else 1.0
        pressed = sum(r for *_, r in recent) / len(recent)  # the mean over the window: against a stop, it chatters
        stopped = moving and span >= 0.9 * c.stop_time and self.schedule.at_stop(pressed, progress)
        threshold, pull_force = self.schedule.update(dt, resistance, moving, progress)
        return threshold, pull_force, stopped
