"""The trial's states, the transitions between them, and the named ways a motion or a trial ends.

:data:`TRANSITIONS` is the state diagram: :class:`pipeline.control.controller.OpeningController` refuses any change
of state not in it, and its module docstring shows :func:`diagram` (tests/test_control.py checks they agree).
"""

from __future__ import annotations

import enum


class TrialState(enum.StrEnum):
    """A trial's state (a str enum: its value is its name in the episode, the app, the log)."""

    APPROACH = "approach"
    GRASP = "grasp"
    PULL = "pull"
    REGRASP = "regrasp"
    HOLD = "hold"
    CLOSE = "close"
    RELEASE = "release"
    SUCCEEDED = "succeeded"
    FAILED = "failed"


class Failure(enum.Enum):
    """Named ways a trial fails."""

    GRASP_FAILED = "grasp failed: no handle between the fingers at the grasp point"
    REGRASP_FAILED = "re-grasp failed: the handle was not where the estimate put it"
    NO_MOTION = "no motion after the allowed force factors"
    IK_INFEASIBLE = "IK infeasible"
    FORCE_LIMIT = "the wrist force reached the trip level below the configured maximum"
    TIMEOUT = "timeout"
    STOPPED = "stopped by the operator: the arm holds where it stopped"
    SLIPPED = "the grasp kept slipping: the part needs more force than the grip holds"
    SENSOR_LOST = "a sensor's readings stopped arriving"
    CLICK_REFUSED = "the click selected no part (the segmenter's reason follows)"


class Outcome(enum.Enum):
    """How one admittance motion (opening or closing) ended, when no Failure ended it. The values are the words
    a trial's reason starts with."""

    BLOCKED = "blocked"
    """Opening: held at the force threshold before the part moved (a force factor follows)."""
    RANGE = "range"
    """Opening: the configured range along the estimate is reached."""
    LIMIT = "limit"
    """No progress while pulling at the threshold: the joint's stop."""
    LIMIT_SLIPPED = "limit (slipped there twice)"
    """The grip gave way twice at one place after the part moved: it goes no further."""
    WORKSPACE = "workspace"
    """The arm can follow no further: crawling at a singularity, a joint pinned at its stop under force, the hand
    lagging its command, or no progress without resistance."""
    CLOSED = "closed"
    """Closing: the hand is back at the grasp pose, or no progress (the part is shut)."""
    CLOSE_REQUESTED = "close requested"
    """Opening: ended by request_close()."""
    SLIP = "slip"
    """The fingers came off the handle (a probe found the hand free): re-grasp."""


S = TrialState
TRANSITIONS: tuple[tuple[TrialState, TrialState, str], ...] = (
    (S.APPROACH, S.GRASP, "at the grasp pose"),
    (S.GRASP, S.PULL, "the fingers hold the handle"),
    (S.PULL, S.REGRASP, "the arm can follow a revolute part no further, or the fingers slipped"),
    (S.REGRASP, S.PULL, "holding the handle again, turned about the axis"),
    (S.PULL, S.HOLD, "opened, when configured to hold open"),
    (S.HOLD, S.CLOSE, "request_close()"),
    (S.PULL, S.CLOSE, "opened: the range, the joint's stop or the workspace edge"),
    (S.CLOSE, S.REGRASP, "as while pulling"),
    (S.REGRASP, S.CLOSE, "as while pulling"),
    (S.PULL, S.RELEASE, "opened, when not configured to close"),
    (S.CLOSE, S.RELEASE, "closed"),
    (S.RELEASE, S.SUCCEEDED, "the fingers open and the hand backs away"),
    *((state, S.FAILED, "a Failure") for state in (S.APPROACH, S.GRASP, S.PULL, S.REGRASP, S.HOLD, S.CLOSE, S.RELEASE)),
)
"""(from, to, why): every change of state a trial may make."""
del S


def allowed(before: TrialState, after: TrialState) -> bool:
    """Whether the diagram has the transition ``before -> after``."""
    return any(a is before and b is after for a, b, _ in TRANSITIONS)


def diagram() -> str:
    """The transition table as text, one ``FROM -> TO: why`` per line (in the controller's module docstring)."""
    width = max(len(a.name) for a, _, _ in TRANSITIONS)
    lines = []
    for a, b, why in TRANSITIONS:
        lines.append(f"    {a.name.ljust(width)} -> {b.name}: {why}")
    return "\n".join(lines)
