"""Leader paths: where the formation's root is at time t, with velocity and acceleration.

Time counts from the fleet's start; before it the leader rests at its start pose. The speed
can ramp up from rest along a min-jerk profile over `ramp_s` seconds (0 = a step to full speed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from fleet.formation.timeline import min_jerk
from fleet.formation.virtual_leader import Kinematics, unicycle_kinematics


@dataclass(frozen=True)
class LeaderState:
    """The leader's reference at one instant: a unicycle pose with v̇ and ω̇."""

    x_m: float
    y_m: float
    theta_rad: float
    v_mps: float
    omega_radps: float
    dv_mps2: float
    domega_radps2: float

    def kinematics(self) -> Kinematics:
        return unicycle_kinematics(self.x_m, self.y_m, self.theta_rad, self.v_mps, self.omega_radps, self.dv_mps2)


class LeaderPath(Protocol):
    def at(self, t_s: float) -> LeaderState: ...


@dataclass(frozen=True)
class SpeedProfile:
    """Distance, speed and tangential acceleration along a path, ramping from rest to `speed_mps`."""

    speed_mps: float
    ramp_s: float = 0.0

    def at(self, t_s: float) -> tuple[float, float, float]:
        if t_s <= 0.0:
            return 0.0, 0.0, 0.0
        v, T = self.speed_mps, self.ramp_s
        if T <= 0.0 or t_s >= T:
            ramp_distance = 0.5 * v * T  # ∫₀¹ s(u) du = 1/2
            return ramp_distance + v * (t_s - T if T > 0.0 else t_s), v, 0.0
        u = t_s / T
        s, ds, _ = min_jerk(u)
        distance = v * T * (2.5 * u**4 - 3.0 * u**5 + u**6)
        return distance, v * s, v * ds / T


@dataclass(frozen=True)
class Line:
    start_x_m: float
    start_y_m: float
    start_theta_rad: float
    profile: SpeedProfile

    def at(self, t_s: float) -> LeaderState:
        distance, v, dv = self.profile.at(t_s)
        c, s = math.cos(self.start_theta_rad), math.sin(self.start_theta_rad)
        return LeaderState(
            self.start_x_m + distance * c, self.start_y_m + distance * s, self.start_theta_rad, v, 0.0, dv, 0.0
        )


@dataclass(frozen=True)
class Circle:
    """A circle through the start pose; positive radius turns left (counter-clockwise)."""

    start_x_m: float
    start_y_m: float
    start_theta_rad: float
    radius_m: float
    profile: SpeedProfile

    def at(self, t_s: float) -> LeaderState:
        distance, v, dv = self.profile.at(t_s)
        r = self.radius_m
        theta0 = self.start_theta_rad
        cx = self.start_x_m - r * math.sin(theta0)
        cy = self.start_y_m + r * math.cos(theta0)
        theta = theta0 + distance / r
        return LeaderState(
            cx + r * math.sin(theta), cy - r * math.cos(theta), theta, v, v / r, dv, dv / r
        )
