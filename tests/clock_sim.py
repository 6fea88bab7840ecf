"""Simulated fleet-time exchanges for the estimator's tests: a client's monotonic clock is the
reference time, a server's fleet time runs at `offset + (1 + drift)·m` of it."""

from __future__ import annotations

import random
from dataclasses import dataclass

from fleet.core.clock_sync import Exchange


@dataclass
class Server:
    """A time server as seen from one client: true offset and drift against the client's clock."""

    offset_s: float
    drift_ppm: float = 0.0
    name: str = "A"
    error_s: float = 0.0
    """A constant error of this server's fleet time (a follower's), within `uncertainty_s`."""
    uncertainty_s: float = 0.0

    def true_offset_s(self, mono_s: float) -> float:
        """Fleet time minus the client's monotonic clock, of the fleet (not of this server)."""
        return self.offset_s + self.drift_ppm * 1e-6 * mono_s

    def fleet_time_s(self, mono_s: float) -> float:
        return mono_s + self.true_offset_s(mono_s) + self.error_s


@dataclass
class Link:
    """One-way delays: `base_s` each way, uniform jitter up to `jitter_s`, the way back `asymmetry_s` longer."""

    base_s: float = 0.0002
    jitter_s: float = 0.0
    asymmetry_s: float = 0.0
    processing_s: float = 0.00005

    def delays(self, rng: random.Random) -> tuple[float, float]:
        forward = self.base_s + rng.uniform(0.0, self.jitter_s)
        back = self.base_s + self.asymmetry_s + rng.uniform(0.0, self.jitter_s)
        return forward, back


def exchange(server: Server, link: Link, t1_s: float, rng: random.Random) -> Exchange:
    """One exact exchange started at the client's monotonic `t1_s`."""
    forward, back = link.delays(rng)
    received = t1_s + forward
    answered = received + link.processing_s
    return Exchange(
        t1_s,
        server.fleet_time_s(received),
        server.fleet_time_s(answered),
        answered + back,
        server.name,
        server.uncertainty_s,
    )
