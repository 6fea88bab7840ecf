"""Rates estimated from measurements, for references that come from a measured robot."""

from __future__ import annotations


class RateEstimator:
    """The time derivative of a measured signal, differenced and low-pass filtered (first order).

    A leader driven by someone else reports v and ω but not v̇ and ω̇, which T needs for the
    virtual leaders' accelerations; differencing amplifies noise, so the difference is smoothed
    with time constant `time_constant_s` (a lag of about that much is the price).
    """

    def __init__(self, time_constant_s: float = 0.2) -> None:
        if time_constant_s < 0.0:
            raise ValueError("time_constant_s must be >= 0")
        self.time_constant_s = time_constant_s
        self.rate = 0.0
        self._last: tuple[float, float] | None = None

    def update(self, t_s: float, value: float) -> float:
        if self._last is not None:
            dt = t_s - self._last[0]
            if dt <= 0.0:
                return self.rate  # the same measurement again
            raw = (value - self._last[1]) / dt
            self.rate += dt / (self.time_constant_s + dt) * (raw - self.rate)
        self._last = (t_s, value)
        return self.rate
