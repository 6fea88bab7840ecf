"""Position guidance for the SITL rover: steer a unicycle to a point and stop within WP_RADIUS.

What ArduRover's GUIDED does with a position target (MAV_CMD_DO_REPOSITION, a guided mission
item, SET_POSITION_TARGET_* with a position): turn toward the point, pivoting in place while the
heading error exceeds WP_PIVOT_ANGLE (skid steering), drive at up to WP_SPEED, slowing so the
deceleration limit stops it at the point, and stop once within WP_RADIUS. Pure: ENU metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fleet.core.angles import wrap_pi

PIVOT_ANGLE_RAD = math.radians(60.0)
"""WP_PIVOT_ANGLE's default: a larger heading error turns the rover on the spot first."""
HEADING_GAIN_PER_S = 2.0
"""Turn rate per radian of heading error."""


@dataclass(frozen=True)
class PositionTarget:
    """A point to drive to (ENU, fleet frame) and the speed to drive there at (m/s; None: WP_SPEED)."""

    x_m: float
    y_m: float
    speed_mps: float | None = None


@dataclass(frozen=True)
class Steering:
    """One step's command toward a position target and what NAV_CONTROLLER_OUTPUT reports."""

    speed_mps: float
    omega_radps: float
    distance_m: float
    bearing_rad: float
    """ENU bearing from the rover to the point."""
    reached: bool


def steer_to(
    pose_enu: tuple[float, float, float],
    target: PositionTarget,
    wp_speed_mps: float,
    wp_radius_m: float,
    decel_mps2: float,
    max_omega_radps: float,
) -> Steering:
    """Speed and turn rate that take a rover at `pose_enu` to `target`; zero once within `wp_radius_m`."""
    x_m, y_m, theta_rad = pose_enu
    dx, dy = target.x_m - x_m, target.y_m - y_m
    distance_m = math.hypot(dx, dy)
    bearing_rad = math.atan2(dy, dx) if distance_m > 0.0 else theta_rad
    if distance_m <= wp_radius_m:
        return Steering(0.0, 0.0, distance_m, bearing_rad, True)
    error_rad = wrap_pi(bearing_rad - theta_rad)
    omega = max(-max_omega_radps, min(max_omega_radps, HEADING_GAIN_PER_S * error_rad))
    cruise = wp_speed_mps if target.speed_mps is None else min(target.speed_mps, wp_speed_mps)
    # slow down so the deceleration limit stops the rover as it enters the radius
    stopping = math.sqrt(2.0 * decel_mps2 * max(0.0, distance_m - 0.5 * wp_radius_m))
    speed = min(cruise, stopping)
    if abs(error_rad) > PIVOT_ANGLE_RAD:
        speed = 0.0
    else:
        speed *= max(0.0, math.cos(error_rad))
    return Steering(speed, omega, distance_m, bearing_rad, False)
