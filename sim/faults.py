"""The faults a SITL rover injects: position noise, telemetry latency and packet loss, seeded.

Pure and on injected time: a link asks whether a message is lost, puts what it sends through a
delay line, and the telemetry asks for a noise sample.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

T = TypeVar("T")


@dataclass(frozen=True)
class FaultSettings:
    position_noise_m: float = 0.0
    latency_s: float = 0.0
    packet_loss: float = 0.0

    def __post_init__(self) -> None:
        if self.position_noise_m < 0.0 or self.latency_s < 0.0 or not 0.0 <= self.packet_loss < 1.0:
            raise ValueError("position_noise_m and latency_s must be >= 0, packet_loss in [0, 1)")


class Faults:
    """One rover's fault injector; every draw comes from one generator seeded by (seed, robot)."""

    def __init__(self, settings: FaultSettings, seed: int, robot_number: int) -> None:
        self.settings = settings
        self._rng = np.random.default_rng([seed & 0xFFFFFFFF, robot_number])
        self.dropped_out = 0
        self.dropped_in = 0

    def lose_outgoing(self) -> bool:
        lost = self.settings.packet_loss > 0.0 and bool(self._rng.random() < self.settings.packet_loss)
        self.dropped_out += lost
        return lost

    def lose_incoming(self) -> bool:
        lost = self.settings.packet_loss > 0.0 and bool(self._rng.random() < self.settings.packet_loss)
        self.dropped_in += lost
        return lost

    def position_noise_m(self) -> tuple[float, float]:
        """(north, east) error of one reported position."""
        sigma = self.settings.position_noise_m
        if sigma <= 0.0:
            return 0.0, 0.0
        north, east = self._rng.normal(0.0, sigma, 2)
        return float(north), float(east)


class DelayLine(Generic[T]):
    """Items released `latency_s` after they were put in, in order."""

    def __init__(self, latency_s: float) -> None:
        self.latency_s = latency_s
        self._queue: deque[tuple[float, T]] = deque()

    def put(self, item: T, now_s: float) -> None:
        self._queue.append((now_s + self.latency_s, item))

    def ready(self, now_s: float) -> list[T]:
        out = []
        while self._queue and self._queue[0][0] <= now_s:
            out.append(self._queue.popleft()[1])
        return out

    def next_release_s(self) -> float | None:
        return self._queue[0][0] if self._queue else None
