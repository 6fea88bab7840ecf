"""How fast the leader drives its path: path time as a function of mission time.

The leader drives its path at a rate r ∈ [0, 1] of the config's timing (1: as configured, 0: stopped
where it is). The rate changes along min-jerk ramps, so the reference stays smooth: with τ(t) the
path time, the reference is the path's state at τ with v·r, ω·r, v̇·r² + v·ṙ and ω̇·r² + ω·ṙ.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

from fleet.core.paths import LeaderPath, LeaderState
from fleet.core.timeline import min_jerk, min_jerk_integral


@dataclass(frozen=True)
class _Ramp:
    """From `rate_from` at mission time `since_s` (path time `tau_s`) to `rate_to` over `ramp_s`."""

    since_s: float
    tau_s: float
    rate_from: float
    rate_to: float
    ramp_s: float

    def rate(self, t_s: float) -> tuple[float, float]:
        if self.ramp_s <= 0.0 or t_s >= self.since_s + self.ramp_s:
            return self.rate_to, 0.0
        s, ds, _ = min_jerk((t_s - self.since_s) / self.ramp_s)
        delta = self.rate_to - self.rate_from
        return self.rate_from + delta * s, delta * ds / self.ramp_s

    def tau(self, t_s: float) -> float:
        dt = t_s - self.since_s
        if self.ramp_s <= 0.0:
            return self.tau_s + self.rate_to * dt
        u = min(dt / self.ramp_s, 1.0)
        ramped = self.rate_from * u * self.ramp_s + (self.rate_to - self.rate_from) * self.ramp_s * min_jerk_integral(u)
        return self.tau_s + ramped + self.rate_to * max(0.0, dt - self.ramp_s)


@dataclass
class PathClock:
    """The rate's ramps in order; before the first change the path runs at rate 1 from 0. A change may be
    planned ahead (`change` at a later time), so the clock answers for any time."""

    ramps: list[_Ramp] = field(default_factory=lambda: [_Ramp(0.0, 0.0, 1.0, 1.0, 0.0)])

    @classmethod
    def resumed(cls, mission_s: float, tau_s: float, rate: float, ramp_s: float) -> PathClock:
        """A clock carrying on from path time `tau_s` at mission time `mission_s`, from rest up to `rate`
        over `ramp_s` (a restarted leader: its fleet stood still while it was away)."""
        return cls([_Ramp(mission_s, tau_s, 0.0, rate, max(0.0, ramp_s))])

    def _at(self, t_s: float) -> _Ramp:
        k = bisect.bisect_right([r.since_s for r in self.ramps], t_s) - 1
        return self.ramps[max(k, 0)]

    def rate(self, t_s: float) -> tuple[float, float]:
        """r and ṙ at mission time t."""
        return self._at(t_s).rate(t_s)

    def tau(self, t_s: float) -> float:
        """Path time at mission time t."""
        return self._at(t_s).tau(t_s)

    def change(self, t_s: float, rate: float, ramp_s: float) -> None:
        """From mission time t, ramp from the rate then to `rate` over `ramp_s` (later ramps are dropped)."""
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"a path rate is in [0, 1] (got {rate})")
        current, _ = self.rate(t_s)
        tau = self.tau(t_s)
        self.ramps = [r for r in self.ramps if r.since_s < t_s]
        self.ramps.append(_Ramp(t_s, tau, current, rate, max(0.0, ramp_s)))
        del self.ramps[:-8]  # the past beyond a few ramps is never asked for

    @property
    def rate_to(self) -> float:
        """The rate the last ramp goes to."""
        return self.ramps[-1].rate_to

    @property
    def stopping(self) -> bool:
        return self.rate_to == 0.0

    def copy(self) -> PathClock:
        return PathClock(list(self.ramps))

    def state(self, path: LeaderPath, t_s: float) -> LeaderState:
        """The leader's reference at mission time t: the path's state at τ(t), its rates scaled."""
        at = path.at(self.tau(t_s))
        r, r_dot = self.rate(t_s)
        if r == 1.0 and r_dot == 0.0:
            return at
        return LeaderState(
            at.x_m,
            at.y_m,
            at.theta_rad,
            at.v_mps * r,
            at.omega_radps * r,
            at.dv_mps2 * r * r + at.v_mps * r_dot,
            at.domega_radps2 * r * r + at.omega_radps * r_dot,
        )
