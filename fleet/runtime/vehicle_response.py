"""Compensation of a real vehicle's response in the control step: a slow trim and a lead, both off by default.

The law C (fleet.core.tracking) assumes a unicycle that moves as commanded, at once. ArduRover measured
(docs/ardurover.md) does not quite: its estimated position moves about 2 % faster and turns about 3 %
faster than its own speed and turn-rate readings, and a little to one side of its heading, so on a circle
the law settles 2 to 4 cm off its slot (a bias, not noise); and it answers a step of speed after about
0.1 s and 0.25 s more. `[bridge] trim_s` adds to (v, ω) the integral of the robot's own along-track error
and of v̄ times its cross-track error, over that time constant, which takes any constant mismatch of speed,
turn rate or heading to zero; `[bridge] lead_s` steers from the pose and reference carried that far ahead.
With both 0 (the default) the law is the paper's, untouched; the trim is frozen while the robot holds or
the safety filter acts, so it learns only from plain tracking.
"""

from __future__ import annotations

import math

from fleet.core.tracking import tracking_error_one
from fleet.core.unicycle import arc_one

MAX_STEP_S = 0.2
"""A longer gap between two steps (a stall) counts as this long in the trim's integral."""
TRIM_FRACTION = 0.1
"""The trim never exceeds this fraction of the robot's speed and turn-rate limits."""


class VehicleResponse:
    """One robot's trim integrals and lead, fixed at construction."""

    def __init__(self, trim_s: float, lead_s: float, max_speed_mps: float, max_omega_radps: float) -> None:
        self.trim_s = trim_s
        self.lead_s = lead_s
        self.max_v = TRIM_FRACTION * max_speed_mps
        self.max_omega = TRIM_FRACTION * max_omega_radps
        self.v_mps = 0.0
        self.omega_radps = 0.0
        """The trims added to the law's command, m/s and rad/s."""
        self._last_s: float | None = None

    def ahead(
        self, reference: tuple[float, float, float, float, float], point: tuple[float, float, float, float] | None
    ) -> tuple[float, float, float, float, float]:
        """The reference (x, y, θ, v̄, ω̄) `lead_s` ahead: at the constant acceleration of its point (vx, vy, ax,
        ay) when given, so that a formation change's speeding up and turning is anticipated; else along its arc."""
        if self.lead_s <= 0.0:
            return reference
        rx, ry, rtheta, rv, romega = reference
        lead = self.lead_s
        if point is None:
            return (*arc_one(rx, ry, rtheta, rv, romega, lead), rv, romega)
        vx, vy, ax, ay = point
        wx, wy = vx + ax * lead, vy + ay * lead
        speed_sq = wx * wx + wy * wy
        if speed_sq < 1e-6 or rv < 0.0:  # near rest or reversing: the arc
            return (*arc_one(rx, ry, rtheta, rv, romega, lead), rv, romega)
        x, y = rx + vx * lead + 0.5 * ax * lead * lead, ry + vy * lead + 0.5 * ay * lead * lead
        return x, y, math.atan2(wy, wx), math.sqrt(speed_sq), (wx * ay - wy * ax) / speed_sq

    def trim(
        self,
        now_s: float,
        pose: tuple[float, float, float],
        reference: tuple[float, float, float, float, float],
        learn: bool,
    ) -> tuple[float, float]:
        """The trims to add this step; they integrate the robot-frame error only when `learn`."""
        if self.trim_s <= 0.0:
            return 0.0, 0.0
        dt = 0.0 if self._last_s is None else min(max(now_s - self._last_s, 0.0), MAX_STEP_S)
        self._last_s = now_s
        if learn and dt > 0.0:
            x_e, y_e, _ = tracking_error_one(*pose, *reference[:3])
            self.v_mps = min(max(self.v_mps + x_e * dt / self.trim_s, -self.max_v), self.max_v)
            step = reference[3] * y_e * dt / self.trim_s
            self.omega_radps = min(max(self.omega_radps + step, -self.max_omega), self.max_omega)
        return self.v_mps, self.omega_radps
