"""Per-link telemetry rates: which message is due when, as MAV_CMD_SET_MESSAGE_INTERVAL sets them.

Pure and on injected time. Each link (client connection) has its own schedule, like ArduPilot's
per-channel rates. A message falling behind by more than its interval is re-phased rather than
sent in a burst, so a stalled process does not flood its clients.
"""

from __future__ import annotations

from collections.abc import Mapping

DEFAULT_INTERVAL = 0
"""SET_MESSAGE_INTERVAL param2 = 0: back to the default rate."""
DISABLED = -1
"""SET_MESSAGE_INTERVAL param2 = -1: stop sending."""
MIN_INTERVAL_S = 0.0025
"""Faster requests are clamped to 400 Hz, Rover's main-loop rate."""


class MessageSchedule:
    """Intervals (seconds, or None when not sent) of the messages a link streams."""

    def __init__(self, defaults_s: Mapping[int, float | None], now_s: float) -> None:
        self._defaults_s = dict(defaults_s)
        self._interval_s: dict[int, float | None] = dict(defaults_s)
        self._next_s: dict[int, float] = {msg_id: now_s for msg_id, interval in defaults_s.items() if interval}

    def knows(self, msg_id: int) -> bool:
        return msg_id in self._defaults_s

    def interval_s(self, msg_id: int) -> float | None:
        return self._interval_s.get(msg_id)

    def set_interval(self, msg_id: int, interval_us: float, now_s: float) -> bool:
        """Apply a SET_MESSAGE_INTERVAL request; False for a message this link cannot stream
        or an interval below -1."""
        if msg_id not in self._defaults_s or interval_us < DISABLED:
            return False
        if interval_us == DISABLED:
            interval: float | None = None
        elif interval_us == DEFAULT_INTERVAL:
            interval = self._defaults_s[msg_id]
        else:
            interval = max(interval_us * 1e-6, MIN_INTERVAL_S)
        self._interval_s[msg_id] = interval
        if interval is None:
            self._next_s.pop(msg_id, None)
        else:
            self._next_s[msg_id] = min(self._next_s.get(msg_id, float("inf")), now_s + interval)
        return True

    def set_rate_hz(self, msg_id: int, rate_hz: float, now_s: float) -> bool:
        """REQUEST_DATA_STREAM's way: a rate, 0 stops."""
        return self.set_interval(msg_id, 1e6 / rate_hz if rate_hz > 0 else DISABLED, now_s)

    def due(self, now_s: float) -> list[int]:
        """Messages to send now, each at most once; their next times move on by their interval."""
        due = []
        for msg_id, next_s in self._next_s.items():
            interval = self._interval_s[msg_id]
            if now_s >= next_s and interval is not None:
                due.append(msg_id)
                following = next_s + interval
                self._next_s[msg_id] = following if following > now_s else now_s + interval
        return due

    def next_due_s(self) -> float | None:
        return min(self._next_s.values(), default=None)
