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
    """[N] the ramp stops here, for a part of reference_size, when the estimate's band at the hand is wide: held
    here, the pull is blocked ..."""
    explore_per_m: float = 16.0
    """[N/m] ... more for a larger part, less for a smaller one (by its front's size as the camera saw it): what
    holds a wardrobe door (a 20 N catch) would crush a jewellery box pressed the wrong way, and a pull refused at
    the cabinets' 20 N leaves a 1 m drawer's catch unbroken ..."""
    reference_size: float = 0.35
    """[m] the front's size at which the ramp stops at explore (the ambiguous cabinet's doors as the camera sees
    them, on which 20 N was tuned)."""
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
    trusted_turn: tuple[float, float] = (math.radians(12.0), math.radians(45.0))
    """[rad] the hand turns as the estimate says in full when the band's direction spread at the hand is below the
    first, not at all above the second (linear between; re-read at each re-solve): a prior that puts a door's hinge
    on the wrong side turned the hand against the door at 5 N m before the first measurement, and a 13 N jolt when
    it let go. Untrusted, the turn is the rotational admittance's: the door turns the hand."""
    stop_noise: float = 3.0
    """[N] no stop is taken while the resistance's step-to-step noise over the window is above this (its successive
    differences' std over sqrt 2): a burst of sensor noise (20 x, 0.3 s) made the hand back off and looked like a
    stop, and a drawer's opening ended at 0.1 m; against a real stop the force chatters at 10-15 Hz, smooth from one
    4 ms step to the next. The stall detector's half second still ends a stop met during a burst."""
    compliance_range: tuple[float, float] = (0.5, 1.0)
    """The admittances (across the motion, and in rotation) are the configured ones scaled by the band's spread
    over tight_band, within this range: stiffer when the band is tight. Not above 1: the configured admittance is
    the most the contact keeps stable (at twice it a 0.2 kg door's grasp shook at +-13 N within 0.25 s)."""
    free_travel: float = 0.015
    """[m] an opening motion counts as moving (the threshold then follows the need) once the hand went this far
    along it in this motion: a hand displaced by the grasp's give while a catch still holds, or stopped soon after
    the start (an early stop), is not a part that moves, and the ramp must go on to break what holds it."""
    small_part: float = 0.3
    """[m] a part smaller than this (its front's size) is pulled slower, at the set speed times its size over this
    (a hand that must turn with a 10 cm door at the cabinets' speed jams it), ..."""
    small_speed: float = 0.25
    """... but not slower than this share of the set speed."""
    accel: float = 0.15
    """[m/s^2] the pull's speed along the motion rises no faster than this (it falls at once): a hand set off at the
    full speed from rest jolts the grasp (the closing's 0.1 m/s step gave a light door 12 N within 4 ms)."""
    rot_compliance_range: tuple[float, float] = (0.5, 2.0)
    """The same for the admittance in rotation: a hand that must turn with a small door it pulls as a drawer (a
    10 cm door turns 0.75 rad/s at the set speed) jams it unless it yields."""
    rot_max: float = 0.3
    """[rad/s per N m] a part smaller than reference_size gets the rotational admittance times (reference_size /
    size)^2, up to this: a door's torque at the grasp is the force times its lever, and the turn it needs is the
    speed over the lever, so holding a small door's turn to a few newtons takes an admittance growing as 1 / lever^2
    (an 8 cm lever held the hand's turn to 0.0016 rad at 15 N, jammed by the grasp's 500 N m/rad). Not above this:
    against that stiffness, at 240 Hz, an admittance over 2 / (500 x 1/240) = 0.96 oscillates, and over half of it
    rings."""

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
            "accel",
            "stop_noise",
            "free_travel",
            "reference_size",
            "small_part",
            "small_speed",
            "rot_max",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"EffortConfig.{name} must be a finite number > 0, got {value}")
        if not 0 < self.ramp_near < 1 or not 0 < self.ceiling <= 1:
            raise ValueError("EffortConfig.ramp_near must be in (0, 1) and ceiling in (0, 1]")
        if not self.start <= self.explore:
            raise ValueError(f"EffortConfig.start ({self.start} N) must not exceed explore ({self.explore} N)")
        for name in ("compliance_range", "rot_compliance_range", "trusted_turn"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"EffortConfig.{name} must be 0 < low <= high, got {(lo, hi)}")

    def explore_for(self, size: float | None) -> float:
        """[N] where the ramp stops behind a wide band for a part whose front is ``size`` [m] (None: unknown, the
        reference): explore + explore_per_m x (size - reference_size), within [start, 1.5 x explore]."""
        if size is None or not math.isfinite(size):
            return self.explore
        value = self.explore + self.explore_per_m * (size - self.reference_size)
        return float(np.clip(value, self.start, 1.5 * self.explore))

    def speed_for(self, size: float | None) -> float:
        """The share of the set speed a part whose front is ``size`` [m] is pulled at (None: 1)."""
        if size is None or not math.isfinite(size):
            return 1.0
        return float(np.clip(size / self.small_part, self.small_speed, 1.0))

    def rot_scale_for(self, size: float | None) -> float:
        """The factor on the rotational admittance for a part whose front is ``size`` [m]: (reference_size /
        size)^2 for a smaller one, else (and for None) 1 (capped at rot_max by the caller)."""
        if size is None or not math.isfinite(size) or size <= 0:
            return 1.0
        return max(1.0, (self.reference_size / size) ** 2)

    def turn_for(self, spread: float) -> float:
        """The share of the estimate's turn the hand is commanded for a band spread ``spread`` [rad] at the hand."""
        lo, hi = self.trusted_turn
        return float(np.clip((hi - spread) / (hi - lo), 0.0, 1.0)) if hi > lo else float(spread <= lo)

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
                 refused: int = 0, size: float | None = None) -> None:  # fmt: skip
        """``refused``: the pulls refused so far in the trial (each raises the ramp's end by escalate); ``size``
        [m]: the part's front as seen (EffortConfig.explore_for; None: unknown)."""
        self.config, self.cap = config, cap
        self.tight = spread <= config.tight_band
        """The band is tight: before the part moves, the ramp may go on to the cap."""
        explore = config.explore_for(size)
        self.ramp_to = cap if self.tight else min(cap, explore + config.escalate * refused)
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


@dataclass(frozen=True)
class EffortStep:
    """What :meth:`PullEffort.step` sets for one control step."""

    threshold: float
    """[N] the admittance law's threshold."""
    pull_force: float
    """[N] below it the law goes at the speed given."""
    speed: float
    """[m/s] the speed to give the law (the set one times speed_share, held to accel)."""
    turn: float
    """The share of the estimate's turn to command (EffortConfig.turn_for)."""
    stopped: bool
    """Opening, the last stop_time looks like the part's stop (never closing: closed is the closing's end)."""


class PullEffort:
    """One admittance motion's effort, for the controller: its :class:`EffortSchedule`, the admittances the band
    gives, and the watch on a stop (:meth:`step`). ``compliance`` [m/s per N] and ``rot_compliance`` [rad/s per N m]
    are the configured admittances; ``p_hand`` (3,) [m] where the grasp point is as the motion starts; the rest as
    :class:`EffortSchedule`'s."""

    def __init__(self, config: EffortConfig, estimate, p_hand: np.ndarray, *, cap: float, need: float | None,
                 closing: bool, refused: int, compliance: float, rot_compliance: float,
                 size: float | None = None) -> None:  # fmt: skip
        """``closing``: the motion closes the part (it moves from the start); ``size`` [m]: the part's front as the
        camera saw it (sets the ramp's end and the speed; None: unknown)."""
        self.config, self.closing = config, closing
        self._start = np.array(p_hand, dtype=float)
        self.free = closing
        """The part moves in this motion: closing, or the hand went free_travel along the opening."""
        self.speed_share = config.speed_for(size)
        """The share of the set speed this part is pulled at (EffortConfig.speed_for)."""
        self.spread = direction_spread(estimate.twist, estimate.band_covariance, estimate.T_world_base, p_hand)
        """[rad] the band's direction spread at the hand as the motion started."""
        self._estimate = estimate
        self.turn = config.turn_for(self.spread)
        """The share of the estimate's turn commanded (EffortConfig.turn_for), re-read at each re-solve."""
        self.schedule = EffortSchedule(config, cap=cap, spread=self.spread, need=need, moving=closing, refused=refused,
                                       size=size)  # fmt: skip
        self.compliance_scale = config.compliance_for(self.spread)
        """The factor on the across-motion admittance (the hand yields more to the part when the band is wide)."""
        self.compliance = self.compliance_scale * compliance
        turn = config.compliance_for(self.spread, rotation=True) * rot_compliance
        self.rot_compliance = min(max(turn, config.rot_max), turn * config.rot_scale_for(size))
        """[rad/s per N m] the band's, raised for a small part up to EffortConfig.rot_max (never lowered)."""
        self._recent: deque[tuple[float, np.ndarray, float, float]] = deque()  # (t, hand, resistance, allowed speed)
        self._speed = 0.0
        """[m/s] the along-motion speed the law gave last step (the motion starts from rest)."""
        self._progress = 1.0
        """The hand's progress over the last stop_time (its speed along the motion over the allowed one)."""

    def need(self, before: float | None) -> float | None:
        """[N] what the part needs, to carry to the trial's next motion: the schedule's, once it moves in this
        one; else ``before`` (what an earlier motion learnt)."""
        return self.schedule.need if self.free else before

    def blocked_at(self, fraction: float) -> float:
        """[N] the threshold to give a blocked-pull detector that fires above ``fraction`` of it: the ramp's end
        (the mean force at 95 % of it), not on its way there."""
        return 0.95 * self.schedule.ramp_to / fraction

    def step(self, t: float, dt: float, p_hand: np.ndarray, force: np.ndarray, direction: np.ndarray, speed: float,
             moving: bool, estimate=None) -> EffortStep:  # fmt: skip
        """One control step at robot time ``t`` [s]: the hand at ``p_hand`` (3,) [m], the wrist ``force`` (3,) [N],
        the motion's unit ``direction`` (3,), the set ``speed`` [m/s] (already slowed for the joints' speed: a
        hand the arm holds back is no stop), ``moving``: the controller's view (the hand
        moved from the grasp; the schedule waits for free_travel too), ``estimate``: the one followed now (a new one
        re-reads ``turn``). The speed it gives is the set one times speed_share, lowered where the law's speed would
        rise faster than ``accel``; a stop is the hand held back by a mean resistance near the threshold over the
        last stop_time, once moving."""
        c, recent = self.config, self._recent
        if estimate is not None and estimate is not self._estimate:
            self._estimate = estimate
            self.turn = c.turn_for(direction_spread(estimate.twist, estimate.band_covariance, estimate.T_world_base,
                                                    p_hand))  # fmt: skip
        resistance = -float(force @ direction)
        self.free = self.free or (moving and float((p_hand - self._start) @ direction) >= c.free_travel)
        threshold, pull_force = self.schedule.update(dt, resistance, self.free, self._progress)
        # the law's speed (admittance_command's) held to accel above the last one; given as the speed it scales
        share = float(np.clip((threshold - resistance) / (threshold - pull_force), -1.0, 1.0))
        set_speed = self.speed_share * speed
        law = min(share * set_speed, self._speed + c.accel * dt)
        allowed = law / share if share > 1e-6 and law < share * set_speed else set_speed
        self._speed = max(law, 0.0)
        recent.append((t, np.array(p_hand, dtype=float), resistance, allowed))
        while recent[-1][0] - recent[0][0] > c.stop_time:
            recent.popleft()
        span = recent[-1][0] - recent[0][0]
        allowed_mean = max(sum(a for *_, a in recent) / len(recent), 0.05 * speed)  # progress: of the allowed speed
        progress = float((recent[-1][1] - recent[0][1]) @ direction) / (span * allowed_mean) if span > 0 else 1.0
        resistances = np.array([r for _, _, r, _ in recent])
        pressed = float(resistances.mean())  # the mean over the window: against a stop it chatters
        jitter = float(np.std(np.diff(resistances)) / math.sqrt(2)) if len(recent) > 2 else 0.0
        stopped = (
            self.free and not self.closing and span >= 0.9 * c.stop_time and jitter < c.stop_noise
            and self.schedule.at_stop(pressed, progress)
        )  # fmt: skip
        self._progress = progress
        return EffortStep(threshold, pull_force, allowed, self.turn, stopped)


def part_size(points_world: np.ndarray) -> float | None:
    """[m] a part's size as the camera saw it (the ``size`` the effort scales with): its points' (N, 3) extent
    along their first principal axis (the 2nd-98th percentile range: a few stray points do not count); None for
    fewer than 20 usable points."""
    points = np.asarray(points_world, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 20 or not np.all(np.isfinite(points)):
        return None
    centred = points - points.mean(axis=0)
    _, _, axes = np.linalg.svd(centred, full_matrices=False)
    along = centred @ axes[0]
    return float(np.percentile(along, 98) - np.percentile(along, 2))
