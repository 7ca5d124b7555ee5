"""The kiosk's demo loop (app.kiosk.AutoDemo), on a stand-in cell: one loop at a time, whatever the operator's
Stop and Start do to it."""

from __future__ import annotations

import threading
import time
from concurrent.futures import Future
from dataclasses import replace

from app.kiosk import AutoDemo
from sim.trial import TrialOutcome, refused


class _SlowCell:
    """Answers the Cell commands the demo uses; a trial takes ``trial_s`` and counts how many run at once."""

    def __init__(self, trial_s: float) -> None:
        self.trial_s, self.running, self.most_at_once, self.trials = trial_s, 0, 0, 0
        self._lock = threading.Lock()

    def wait_idle(self, timeout=None) -> bool:
        return True

    def reset(self, choice) -> Future:
        done = Future()
        done.set_result(None)
        return done

    def run_click(self, handle: int):
        with self._lock:
            self.running += 1
            self.most_at_once = max(self.most_at_once, self.running)
        time.sleep(self.trial_s)
        with self._lock:
            self.running -= 1
            self.trials += 1
        return replace(TrialOutcome.unscored("fake", 0, refused("a fake trial")), opened_fraction=1.0)


def test_stop_then_start_during_a_trial_keeps_one_demo_loop():
    """Stop leaves the demo after the running trial; a Start before that trial ends carries the same loop on (two
    loops once drove the cell in turn, each starting trials)."""
    cell = _SlowCell(trial_s=0.3)
    demo = AutoDemo(cell, pause=0.01)
    demo.start()
    deadline = time.monotonic() + 5
    while cell.running == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    for _ in range(5):  # Stop and Start, again and again, while a trial runs
        demo.stop()
        demo.start()
    time.sleep(1.0)
    loops = [t for t in threading.enumerate() if t.name == "ajar-kiosk" and t.is_alive()]
    assert len(loops) == 1 and cell.most_at_once == 1
    assert cell.trials >= 2  # the loop went on
    demo.stop()
    deadline = time.monotonic() + 5
    while any(t.name == "ajar-kiosk" and t.is_alive() for t in threading.enumerate()) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(t.name == "ajar-kiosk" and t.is_alive() for t in threading.enumerate())
    trials = cell.trials
    demo.start()  # a stopped demo starts again
    time.sleep(0.8)
    assert cell.trials > trials and cell.most_at_once == 1
    demo.stop()


def test_the_kiosk_keeps_each_outcome_without_its_per_step_log():
    """200 kept outcomes with their StepRecords were most of a kiosk soak's memory growth (0.36 MB a trial)."""
    from dataclasses import replace

    from app.kiosk import slim
    from sim.trial import TrialOutcome, refused

    result = replace(refused("a test"), log=[object()] * 300)
    outcome = TrialOutcome.unscored("cabinet", 7, result)
    kept = slim(outcome)
    assert kept.result.log == [] and len(outcome.result.log) == 300  # the original is left as it was
    assert (kept.seed, kept.result.reason, kept.result.state) == (7, result.reason, result.state)
