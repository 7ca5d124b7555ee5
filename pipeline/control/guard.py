"""The robot as one trial reads it: sensor dropouts bridged, the force limit, the timeout and Stop checked at every
control step. Whatever ends the trial from inside a motion -- Stop, the timeout, the force trip, a sensor that stopped
arriving -- is raised as :class:`TrialEndedError`, the one way it travels to the controller's dispatcher
(:meth:`pipeline.control.controller.OpeningController.run`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pipeline.control.states import Failure
from pipeline.robot_interface import RobotInterface


class TrialEndedError(Exception):
    """Ends the trial from wherever it is (a motion's step, a sensor read) with a Failure."""

    def __init__(self, failure: Failure, detail: str = "") -> None:
        super().__init__(failure.value + (f": {detail}" if detail else ""))
        self.failure, self.detail = failure, detail


class GuardedRobot:
    """Reads of ``robot`` that tolerate dropouts for up to ``max_dropped_time`` [s], and the checks that hold in
    every state: the wrist force below ``trip_force`` [N], the trial within ``timeout`` [s] of robot time (time
    spent holding open, :attr:`held`, does not count), and Stop. Commands go to ``robot`` directly."""

    def __init__(self, robot: RobotInterface, *, max_dropped_time: float, trip_force: float, timeout: float) -> None:
        self.robot = robot
        self.max_dropped_time, self.trip_force, self.timeout = max_dropped_time, trip_force, timeout
        self.now = 0.0
        """[s] robot time since the trial started."""
        self.held = 0.0
        """[s] robot time spent holding the part open (not counted toward the timeout)."""
        self.max_force = 0.0
        """[N] the largest wrist force read."""
        self.dropped = 0
        """Joint and wrench readings that did not arrive."""
        self.stop_requested = False
        self.last_pose: np.ndarray | None = None
        """(4, 4) the last hand pose that arrived."""
        self._last_joints: np.ndarray | None = None
        self._last_wrench = np.zeros(6)
        self._wrench_time = -np.inf  # [s] robot time of the last wrench read (the force limit holds every step)
        self._wrench_ok_time = 0.0  # [s] robot time of the last wrench reading that arrived

    @property
    def dt(self) -> float:
        return self.robot.dt

    def read_wrench(self) -> np.ndarray:
        """(6,) the wrist wrench (the last one for a reading that did not arrive, for up to max_dropped_time: then
        the trial ends with SENSOR_LOST). Keeps the largest force, and trips at trip_force: the spike still rising
        must stay below the maximum."""
        reading = self.robot.read_wrench()
        self._wrench_time = self.now
        if np.all(np.isfinite(reading)):
            self._last_wrench = reading
            self._wrench_ok_time = self.now
        else:
            self.dropped += 1
            if self.now - self._wrench_ok_time > self.max_dropped_time:
                raise TrialEndedError(Failure.SENSOR_LOST, "the wrist force")
        norm = float(np.linalg.norm(self._last_wrench[:3]))
        self.max_force = max(self.max_force, norm)
        if norm > self.trip_force:
            raise TrialEndedError(Failure.FORCE_LIMIT)
        return self._last_wrench

    def read_joints(self) -> np.ndarray:
        """(7,) [rad] a joint reading; one that did not arrive (NaN) is waited for, a control period at a time,
        for up to max_dropped_time (then the trial ends with SENSOR_LOST)."""
        q = self._read(self.robot.read_joints)
        self._last_joints = q
        return q

    def read_pose(self) -> np.ndarray:
        """(4, 4) the hand pose from a joint reading, waited for like :meth:`read_joints`."""
        self.last_pose = self._read(self.robot.read_T_world_ee)
        return self.last_pose

    def read_hand(self, dropped_for: float) -> tuple[np.ndarray, bool, float]:
        """Within a motion, without waiting: (the hand pose (4, 4), whether it is a fresh reading, [s] how long the
        readings have been missing). A reading that did not arrive carries the last one on; missing for more than
        max_dropped_time ends the trial with SENSOR_LOST."""
        reading = self.robot.read_T_world_ee()
        if np.all(np.isfinite(reading)):
            self.last_pose = reading
            return reading, True, 0.0
        self.dropped += 1
        if dropped_for + self.dt > self.max_dropped_time:
            raise TrialEndedError(Failure.SENSOR_LOST, "the joints")
        return self.last_pose, False, dropped_for + self.dt

    def _read(self, read: Callable[[], np.ndarray]) -> np.ndarray:
        waited = 0.0
        while True:
            value = read()
            if np.all(np.isfinite(value)):
                return value
            self.dropped += 1
            if waited >= self.max_dropped_time:
                raise TrialEndedError(Failure.SENSOR_LOST, "the joints")
            self.step()
            waited += self.dt

    def latest_joints(self) -> np.ndarray | None:
        """(7,) [rad] the latest joint reading that arrived, without waiting (to halt the arm where it is); None if
        none ever did."""
        q = self.robot.read_joints()
        if np.all(np.isfinite(q)):
            self._last_joints = q
        return self._last_joints

    def step(self) -> None:
        """One control period: the robot steps, then :meth:`tick`."""
        self.robot.step()
        self.tick()

    def tick(self) -> None:
        """After every control step of every phase: Stop, the timeout, and the force limit (a phase that does not
        read the wrist force itself -- the approach, a return, a re-grasp's moves, the hold -- has it read here)."""
        self.now += self.dt
        if self.stop_requested:
            raise TrialEndedError(Failure.STOPPED)
        if self.now - self.held > self.timeout:
            raise TrialEndedError(Failure.TIMEOUT)
        if self.now - self._wrench_time > 1.5 * self.dt:
            self.read_wrench()

    def halt(self) -> None:
        """Hold the arm where it is, keeping the grasp (after Stop)."""
        q = self.latest_joints()
        if q is not None:
            self.robot.command_joints(q)
        self.robot.step()

    def relax(self) -> None:
        """Hold the arm where it is (no force builds up) and let go."""
        q = self.latest_joints()
        if q is not None:
            self.robot.command_joints(q)
        self.robot.open_gripper()
        self.robot.step()
