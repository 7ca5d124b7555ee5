"""Refusals logged without letting a client flood the log: each line cut short, a few lines per window, and the
ones held back counted on the next line written. The server's gate (app.gate) and its origin guard (app.origin)
write their refusals here: they were one WARNING line each, without a rate limit, with the client's text verbatim
(a GUI update's uuid may be 50 MB)."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

MAX_CHARS = 200
"""A refusal's logged text is cut to this many characters (its length is said)."""
BURST = 5
"""Refusal lines written per window ..."""
WINDOW_S = 10.0
"""[s] ... of this length; the rest are counted, and the next line written says how many."""


def clip(text: object, max_chars: int = MAX_CHARS) -> str:
    """``text`` as a string of at most about ``max_chars`` characters, saying how long it was when cut."""
    text = str(text)
    return text if len(text) <= max_chars else f"{text[:max_chars]}... ({len(text)} characters)"


class RefusalLog:
    """WARNING lines for refusals, at most ``burst`` per ``window_s`` [s], each clipped to ``max_chars``."""

    def __init__(self, logger: logging.Logger, *, burst: int = BURST, window_s: float = WINDOW_S,
                 max_chars: int = MAX_CHARS, clock: Callable[[], float] = time.monotonic) -> None:  # fmt: skip
        if burst < 1 or not window_s > 0 or max_chars < 1:
            raise ValueError(f"RefusalLog needs burst >= 1, window_s > 0, max_chars >= 1; got {burst}, {window_s}, "
                             f"{max_chars}")  # fmt: skip
        self.logger, self.burst, self.window_s, self.max_chars, self.clock = logger, burst, window_s, max_chars, clock
        self._lock = threading.Lock()
        self._window_start, self._written, self._held_back = -float("inf"), 0, 0

    def warning(self, text: str) -> None:
        """Log ``text`` (clipped) unless this window's lines are spent; then count it for the next line."""
        with self._lock:
            now = self.clock()
            if now - self._window_start >= self.window_s:
                self._window_start, self._written = now, 0
            if self._written >= self.burst:
                self._held_back += 1
                return
            self._written += 1
            held_back, self._held_back = self._held_back, 0
        more = f" ({held_back} more refused before this, not logged)" if held_back else ""
        self.logger.warning("%s%s", clip(text, self.max_chars), more)
