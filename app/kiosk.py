"""Auto-demo: the kiosk mode. Opens the ambiguous cabinet's four doors in turn with scripted clicks on their
handles, forever, loading the scene afresh before each trial -- through the same Cell commands an operator's
clicks use (sim.cell), so the kiosk shows exactly what the operator would see."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import replace

from sim.cell import CABINET, BusyError, Cell, SceneChoice, StoppedError

log = logging.getLogger("ajar.kiosk")
MAX_RESULTS = 200
"""Demo trials whose summaries the kiosk keeps (it runs forever)."""


class AutoDemo:
    """Runs the demo loop on its own thread while enabled."""

    def __init__(self, cell: Cell, pause: float = 2.0, doors: tuple[int, ...] = (0, 1, 2, 3)) -> None:
        self.cell = cell
        self.pause = pause
        """[s] between trials, for the audience to see the result."""
        self.doors = doors
        self.trials = 0
        """Trials the demo has started."""
        self.results: deque[tuple[int, object]] = deque(maxlen=MAX_RESULTS)
        """(door, sim.trial.TrialOutcome) of the last MAX_RESULTS finished demo trials, each without its per-step
        log (:func:`slim`)."""
        self._enabled = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        """The loop's thread while it runs (it clears this, under the lock, as it leaves)."""

    @property
    def enabled(self) -> bool:
        return self._enabled.is_set()

    def start(self) -> None:
        """Run the demo; a loop still finishing its trial after stop() carries on instead of a second one starting
        beside it (two loops once drove the cell in turn)."""
        with self._lock:
            self._enabled.set()
            if self._thread is None:
                self._thread = threading.Thread(target=self._loop, name="ajar-kiosk", daemon=True)
                self._thread.start()

    def stop(self) -> None:
        """Leave the demo after the running trial (it is not interrupted)."""
        self._enabled.clear()

    def _loop(self) -> None:
        door_index = 0
        while True:
            with self._lock:  # leave only where start() can see it: it then starts a new loop
                if not self.enabled:
                    self._thread = None
                    return
            door = self.doors[door_index % len(self.doors)]
            try:
                self.cell.wait_idle()
                self.cell.reset(SceneChoice(CABINET, 0, door)).result(timeout=60)
                if not self.enabled:
                    break
                self.trials += 1
                summary = self.cell.run_click(handle=door)
                self.results.append((door, slim(summary)))
                log.info("auto-demo door %d: %.0f %% opened", door, 100 * summary.opened_fraction)
            except BusyError:
                pass  # an operator's trial was running: try again after it
            except StoppedError:
                log.info("auto-demo stopped on door %d", door)
            except Exception:  # noqa: BLE001 -- the kiosk carries on with the next door
                log.exception("auto-demo trial on door %d failed", door)
            door_index += 1
            time.sleep(self.pause)


def slim(outcome):
    """``outcome`` (sim.trial.TrialOutcome) without its controller's per-step log (the result's StepRecords, with
    their covariances: 0.36 MB a sliding-door trial, pickled). A kiosk keeps MAX_RESULTS of them: with the logs, a
    200-trial soak's memory grew by about that much a trial until the deque was full."""
    return replace(outcome, result=replace(outcome.result, log=[]))
