"""A recurring problem logged at most once a period, so a flood of bad input cannot flood the log."""

from __future__ import annotations

import logging


class RateLimitedLog:
    """Log a recurring problem at most once per `period_s`, with the count of those suppressed."""

    def __init__(self, log: logging.Logger, period_s: float = 5.0) -> None:
        self._log = log
        self._period_s = period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, topic: str, message: str, now_s: float) -> None:
        last = self._last.get(topic)
        if last is not None and now_s - last < self._period_s:
            self._suppressed[topic] = self._suppressed.get(topic, 0) + 1
            return
        suppressed = self._suppressed.pop(topic, 0)
        suffix = f" ({suppressed} more since last report)" if suppressed else ""
        self._log.warning("%s%s", message, suffix)
        self._last[topic] = now_s
