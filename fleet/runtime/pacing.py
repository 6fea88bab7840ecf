"""The control loop's clock: periods on absolute deadlines, missed ones counted, never drifting."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator


class Pacer:
    """Wait for the next period boundary; a loop that overran skips the periods it missed."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._next = time.monotonic()

    def wait(self, stop: threading.Event) -> int:
        """Sleep until the next period (or until `stop`); returns how many periods were missed."""
        self._next += self.period_s
        delay = self._next - time.monotonic()
        missed = 0
        if delay < 0.0:
            missed = int(-delay / self.period_s) + 1
            self._next += missed * self.period_s
            delay += missed * self.period_s
        stop.wait(delay)
        return missed

    def periods(self, stop: threading.Event, duration_s: float | None = None) -> Iterator[int]:
        """Yield once per period, with how many periods were missed before it, until `stop` is
        set or `duration_s` has passed."""
        started = time.monotonic()
        missed = 0
        while not stop.is_set():
            if duration_s is not None and time.monotonic() - started >= duration_s:
                return
            yield missed
            missed = self.wait(stop)
