"""What ends an admittance motion, detected from the stream of control-step samples.

Each detector is a small object with ``update(sample) -> Event | None``, fed one :class:`Sample` per control step
by :meth:`pipeline.control.controller.OpeningController._admittance` and tested alone on recorded samples
(tests/test_control.py):

- :class:`SlipDetector`: the wrist force fell from its peak to a fraction of it within a short window -- the
  fingers may have come off the handle (a probe across the motion then tells a free hand from a held part);
- :class:`BlockedDetector`: before the part moved, the pull held near the force threshold without motion;
- :class:`StallDetector`: once moving, no progress over a window -- against resistance (the joint's stop) or
  without it (the arm cannot go on);
- :class:`WorkspaceEdgeDetector`: the arm at the edge of its workspace -- crawling at a singularity, a joint
  pinned at its stop while the force builds, or the hand lagging its command.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Sample:
    """One control step as the detectors see it."""

    t: float
    """[s] robot time."""
    dt: float
    """[s] control period."""
    force: np.ndarray
    """(3,) [N] the wrist force, world frame."""
    p_hand: np.ndarray
    """(3,) [m] the hand's position, world frame."""
    moving: bool
    """The part has moved since the grasp (always, closing)."""
    resistance: float = 0.0
    """[N] the force against the estimated motion."""
    speed_scale: float = 1.0
    """The pull's speed as a share of its set speed, slowed so that no joint moves faster than its limit."""
    q_cmd: np.ndarray | None = None
    """(dof,) [rad] the commanded joints after this step."""
    tracking_error: float = 0.0
    """[m] how far the commanded joints' hand lags the admittance command."""

    @property
    def force_norm(self) -> float:
        return float(np.linalg.norm(self.force))


class EventKind(enum.Enum):
    SLIP_SUSPECTED = "slip suspected"
    BLOCKED = "blocked"
    STALLED = "stalled"
    WORKSPACE_EDGE = "workspace edge"


@dataclass(frozen=True)
class Event:
    kind: EventKind
    t: float
    """[s] when it was detected."""
    force: np.ndarray | None = None
    """BLOCKED: (3,) [N] the mean wrist force over the blocked pull's last ``time``."""
    peak: float = 0.0
    """SLIP_SUSPECTED: [N] the force peak it fell from ..."""
    t_peak: float = 0.0
    """... at this robot time [s]."""
    resisted: bool = False
    """STALLED: the mean resistance over the window reached the pull force (the joint's stop)."""
    detail: str = ""
    """WORKSPACE_EDGE: which sign of the edge."""


class SlipDetector:
    """The force fell, within ``window`` [s], from a peak of at least ``min_force`` [N] to below ``drop`` of it
    (the last three samples), once ``window`` has passed since ``t_start`` (a motion's own start-up transient).

    After a probe found the part held (:meth:`held`) the detector is quiet for ``holdoff`` [s] (the pull's own
    force swings meanwhile), but it keeps the force's peak over that time, the suspected peak included. If, at the
    holdoff's end, the force is below ``drop`` of that peak (the peak after the force came back, if it did), it
    suspects a slip at once: the fingers may have come off during the holdoff, or the probe was wrong. Measured on
    the cabinet's hinged door with a 12 N grip: the probe found the grip holding, the fingers slid off 0.35 s later
    (12.5 -> 0.6 N in one step), and the hand then followed its estimate through free air for 11 s with no force
    left to fall from."""

    def __init__(self, t_start: float, *, window: float, min_force: float, drop: float, holdoff: float) -> None:
        self.t_start, self.window, self.min_force, self.drop, self.holdoff = t_start, window, min_force, drop, holdoff
        self._recent: deque[tuple[float, float]] = deque()  # (t, |F|) over the last window
        self._quiet_until = 0.0
        self._held_peak: tuple[float, float] | None = None  # (t, |F|) the peak since a probe found the part held
        self._last_held: float | None = None  # t_peak of the last suspicion a probe found held
        self._reloaded = False  # since then the force came back (the peak kept is the one after the verdict)

    def update(self, sample: Sample) -> Event | None:
        if sample.t - self.t_start <= self.window:
            return None
        force = sample.force_norm
        self._recent.append((sample.t, force))
        while sample.t - self._recent[0][0] > self.window:
            self._recent.popleft()
        last = [f for _, f in list(self._recent)[-3:]]
        if sample.t < self._quiet_until:
            if self._held_peak is not None:
                if not self._reloaded and force >= self.drop * self._held_peak[1]:  # the grip carries load again:
                    self._reloaded, self._held_peak = True, (sample.t, force)  # a fall is from the peak after it
                elif force >= self._held_peak[1]:
                    self._held_peak = (sample.t, force)
            return None
        if self._held_peak is not None:  # the holdoff is over: did the force fall meanwhile?
            (t_peak, peak), self._held_peak = self._held_peak, None
            if peak >= self.min_force and all(f < self.drop * peak for f in last):
                return Event(EventKind.SLIP_SUSPECTED, sample.t, peak=peak, t_peak=t_peak)
        t_peak, peak = max(self._recent, key=lambda tf: tf[1])
        if peak >= self.min_force and all(f < self.drop * peak for f in last):
            return Event(EventKind.SLIP_SUSPECTED, sample.t, peak=peak, t_peak=t_peak)
        return None

    def held(self, t: float, suspected: Event | None = None) -> None:
        """A probe found the part held at ``t`` [s] after the slip ``suspected``: forget the force history and
        stay quiet for ``holdoff`` [s], keeping the peak meanwhile. A suspicion found held twice (the same peak) is
        not looked at again; a new peak is."""
        self._recent, self._quiet_until = deque(), t + self.holdoff
        again = suspected is not None and suspected.t_peak == self._last_held
        self._held_peak = (suspected.t_peak, suspected.peak) if suspected is not None and not again else (t, 0.0)
        self._reloaded = self._held_peak[1] == 0.0
        self._last_held = None if suspected is None else suspected.t_peak


class BlockedDetector:
    """Before the part moved: the wrist force, averaged over the last ``time`` [s], above ``fraction`` of
    ``threshold`` [N], the hand still meanwhile. The whole force counts, not only its part against the pull: a part
    that gives no way pushes back across the pull as well, and all of that reaction is what the force factor learns
    from. The average, not every sample: against a stiff stop the regulated pull swings (10-34 N three times a
    second, measured on a door pushed shut), and a dip must not start the count again.

    Two more ways a pull is blocked, the hand still or not: the average stays high for ``hold`` [s] while the part
    has not moved (a grasp jammed by a wrong axis swings the hand +-2 mm at 3 Hz, never still, never 5 mm from the
    grasp: measured on an outside cabinet, where it went on until the timeout), or one sample reaches ``spike`` [N]
    (the force climbing to the trip faster than the average can tell)."""

    def __init__(self, *, threshold: float, fraction: float, time: float, still: float = 0.002,
                 hold: float = math.inf, spike: float = math.inf) -> None:  # fmt: skip
        """``still`` [m]: the hand moved less than this over the window (a part giving way slowly under a pull
        that its own constraint steers is not blocked: it gets ``moving`` before ``hold`` has passed)."""
        self.threshold, self.fraction, self.time, self.still = threshold, fraction, time, still
        self.hold, self.spike = hold, spike
        self._high_since: float | None = None  # [s] since when the window's average has been high
        self._window: deque[tuple[float, float, np.ndarray, np.ndarray]] = deque()  # (dt, |F|, F, hand) over `time`
        self._span, self._norm_sum, self._force_sum = 0.0, 0.0, np.zeros(3)  # running sums over the window

    def update(self, sample: Sample) -> Event | None:
        if sample.moving:
            self._window.clear()
            self._span, self._norm_sum, self._force_sum = 0.0, 0.0, np.zeros(3)
            self._high_since = None
            return None
        norm = sample.force_norm
        if norm >= self.spike:
            return Event(EventKind.BLOCKED, sample.t, force=np.array(sample.force, dtype=float))
        self._window.append((sample.dt, norm, sample.force, sample.p_hand))
        self._span += sample.dt
        self._norm_sum += norm
        self._force_sum = self._force_sum + sample.force
        while self._span - self._window[0][0] >= self.time - 1e-9:  # keep just `time` of samples
            dt, old_norm, old_force, _ = self._window.popleft()
            self._span -= dt
            self._norm_sum -= old_norm
            self._force_sum = self._force_sum - old_force
        if self._span < self.time - 1e-9:
            return None
        if self._norm_sum / len(self._window) <= self.fraction * self.threshold:
            self._high_since = None
            return None
        self._high_since = sample.t if self._high_since is None else self._high_since
        hand = np.array([p for *_, p in self._window])  # only under a strong pull: is the hand still?
        still = float(np.linalg.norm(hand - hand[-1], axis=1).max()) < self.still
        if still or sample.t - self._high_since >= self.hold - 1e-9:
            return Event(EventKind.BLOCKED, sample.t, force=self._force_sum / len(self._window))
        return None


class StallDetector:
    """Once moving: the hand got less than ``distance`` [m] further over ``time`` [s]; ``resisted`` when the mean
    resistance over that window reached ``pull_force`` [N]. The first window starts at ``t_start`` from
    ``p_start`` (3,) [m]."""

    def __init__(self, t_start: float, p_start: np.ndarray, *, time: float, distance: float, pull_force: float):
        self.time, self.distance, self.pull_force = time, distance, pull_force
        self._start, self._p = t_start, np.array(p_start, dtype=float)
        self._resistance: list[float] = []

    def update(self, sample: Sample) -> Event | None:
        if sample.t - self._start >= self.time:
            progressed = np.linalg.norm(sample.p_hand - self._p) >= self.distance
            if sample.moving and not progressed:
                resisted = bool(np.mean(self._resistance) >= self.pull_force) if self._resistance else False
                return Event(EventKind.STALLED, sample.t, resisted=resisted)
            self._start, self._p, self._resistance = sample.t, sample.p_hand.copy(), []
        self._resistance.append(sample.resistance)
        return None

    def restart(self, t: float, p_hand: np.ndarray) -> None:
        """Start the window again at ``t`` [s] from ``p_hand`` (3,) [m] (after a probe moved the hand)."""
        self._start, self._p = t, np.array(p_hand, dtype=float)


class WorkspaceEdgeDetector:
    """Once moving: the speed scale below ``min_speed_scale`` (a singularity); a joint within ``margin`` [rad] of
    its limits (``lower``, ``upper`` (dof,)) for ``pinned_time`` [s] while the force passed ``threshold`` [N]; or the
    commanded hand ``max_tracking_error`` [m] off the admittance command."""

    def __init__(self, lower: np.ndarray, upper: np.ndarray, *, margin: float, min_speed_scale: float,
                 pinned_time: float, threshold: float, max_tracking_error: float) -> None:  # fmt: skip
        self.lower, self.upper, self.margin = np.asarray(lower), np.asarray(upper), margin
        self.min_speed_scale, self.pinned_time, self.threshold = min_speed_scale, pinned_time, threshold
        self.max_tracking_error = max_tracking_error
        self._pinned_for, self._pinned_force = 0.0, 0.0

    def update(self, sample: Sample) -> Event | None:
        if sample.moving and sample.speed_scale < self.min_speed_scale:
            return Event(EventKind.WORKSPACE_EDGE, sample.t, detail="crawling: a singularity")
        q = sample.q_cmd
        pinned = bool(np.any((q <= self.lower + self.margin) | (q >= self.upper - self.margin)))
        self._pinned_for = self._pinned_for + sample.dt if pinned else 0.0
        self._pinned_force = max(self._pinned_force, sample.force_norm) if pinned else 0.0
        if sample.moving and self._pinned_for >= self.pinned_time and self._pinned_force > self.threshold:
            return Event(EventKind.WORKSPACE_EDGE, sample.t, detail="a joint pinned at its limit under force")
        if sample.tracking_error > self.max_tracking_error:
            return Event(EventKind.WORKSPACE_EDGE, sample.t, detail=f"the hand lags by {sample.tracking_error:.3f} m")
        return None
