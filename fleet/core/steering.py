"""What a robot commands: the law C while its reference moves, a rest policy while it does not.

Theorem 1 needs a reference that keeps moving: with v̄ = ω̄ = 0, C stabilises x_e and θ_e but
leaves y_e where it is, and no smooth static feedback can park a unicycle (Brockett). So while
a reference rests the fleet switches, per robot, to one of:

- "park" (default): the polar-coordinate law of Aicardi et al. (1995), which is not smooth at
  the goal and so escapes Brockett. With e the distance to the slot, α the angle from the
  robot's heading to the line towards the slot and ϑ the angle of that line from the slot's
  heading: v = k_ρ cos α · e, ω = k_α α + k_ρ (sin α cos α / α)(α + h ϑ). Along it
  V = ½e² + ½(α² + hϑ²) has V̇ = −k_ρ cos²α e² − k_α α² ≤ 0, so the robot reaches its slot
  pose. Inside `tolerance_m` it only turns to the slot's heading.
- "hold": zero speed; the robot stays wherever it is (the paper's Remark 3: stable, not
  convergent).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from fleet.core.angles import wrap_angle, wrap_pi
from fleet.core.arrays import Array
from fleet.core.tracking import Gains, control, control_one, tracking_error, tracking_error_one
from fleet.core.virtual_leader import UnicyclePose

REST_SPEED_MPS = 1e-3
REST_RATE_RADPS = 1e-3


@dataclass(frozen=True)
class RestPolicy:
    policy: Literal["park", "hold"] = "park"
    k_rho: float = 0.5
    k_alpha: float = 1.5
    h: float = 1.0
    tolerance_m: float = 0.02


def resting(v_mps: Array | float, omega_radps: Array | float) -> NDArray[np.bool_]:
    """Where a reference moving at (v, ω) counts as at rest, where the tracking law C cannot converge."""
    return (np.abs(v_mps) < REST_SPEED_MPS) & (np.abs(omega_radps) < REST_RATE_RADPS)


def at_rest(reference: UnicyclePose) -> NDArray[np.bool_]:
    return resting(reference.v_mps, reference.omega_radps)


def park(x_m: Array, y_m: Array, theta_rad: Array, goal: UnicyclePose, rest: RestPolicy) -> tuple[Array, Array]:
    """Aicardi's point-stabilising law towards the goal pose."""
    dx = goal.x_m - np.asarray(x_m, dtype=np.float64)
    dy = goal.y_m - np.asarray(y_m, dtype=np.float64)
    e = np.hypot(dx, dy)
    line = np.arctan2(dy, dx)
    alpha = wrap_angle(line - theta_rad)
    vartheta = wrap_angle(line - goal.theta_rad)
    sinc_term = np.where(np.abs(alpha) > 1e-9, np.sin(alpha) * np.cos(alpha) / np.where(alpha == 0.0, 1.0, alpha), 1.0)
    v = rest.k_rho * np.cos(alpha) * e
    omega = rest.k_alpha * alpha + rest.k_rho * sinc_term * (alpha + rest.h * vartheta)
    near = e < rest.tolerance_m
    align = rest.k_alpha * np.sin(wrap_angle(goal.theta_rad - np.asarray(theta_rad)))
    return np.where(near, 0.0, v), np.where(near, align, omega)


def steer(
    x_m: Array | float,
    y_m: Array | float,
    theta_rad: Array | float,
    reference: UnicyclePose,
    gains: Gains,
    rest: RestPolicy,
) -> tuple[Array, Array, Array]:
    """(v, ω) for robots at the given poses, and their tracking error norm |(x_e, y_e)|."""
    error = tracking_error(x_m, y_m, theta_rad, reference)
    v, omega = control(error, reference, gains)
    resting = at_rest(reference)
    if np.any(resting):
        if rest.policy == "park":
            v_rest, omega_rest = park(np.asarray(x_m), np.asarray(y_m), np.asarray(theta_rad), reference, rest)
        else:
            v_rest, omega_rest = np.zeros_like(v), np.zeros_like(omega)
        v, omega = np.where(resting, v_rest, v), np.where(resting, omega_rest, omega)
    return v, omega, np.hypot(error.x_m, error.y_m)


def park_one(
    x_m: float, y_m: float, theta_rad: float, goal_x_m: float, goal_y_m: float, goal_theta_rad: float, rest: RestPolicy
) -> tuple[float, float]:
    """`park` for one robot in plain floats."""
    dx, dy = goal_x_m - x_m, goal_y_m - y_m
    e = math.hypot(dx, dy)
    if e < rest.tolerance_m:
        return 0.0, rest.k_alpha * math.sin(wrap_pi(goal_theta_rad - theta_rad))
    line = math.atan2(dy, dx)
    alpha = wrap_pi(line - theta_rad)
    vartheta = wrap_pi(line - goal_theta_rad)
    sinc_term = math.sin(alpha) * math.cos(alpha) / alpha if abs(alpha) > 1e-9 else 1.0
    v = rest.k_rho * math.cos(alpha) * e
    return v, rest.k_alpha * alpha + rest.k_rho * sinc_term * (alpha + rest.h * vartheta)


def steer_one(
    x_m: float,
    y_m: float,
    theta_rad: float,
    reference: tuple[float, float, float, float, float],
    gains: Gains,
    rest: RestPolicy,
) -> tuple[float, float, float]:
    """`steer` for one robot in plain floats: `reference` is (x, y, θ, v̄, ω̄) of its virtual leader.
    The same (v, ω, |(x_e, y_e)|) as the batched law, without numpy's cost per call on one number."""
    ref_x, ref_y, ref_theta, ref_v, ref_omega = reference
    x_e, y_e, theta_e = tracking_error_one(x_m, y_m, theta_rad, ref_x, ref_y, ref_theta)
    if abs(ref_v) < REST_SPEED_MPS and abs(ref_omega) < REST_RATE_RADPS:
        if rest.policy == "park":
            v, omega = park_one(x_m, y_m, theta_rad, ref_x, ref_y, ref_theta, rest)
        else:
            v, omega = 0.0, 0.0
    else:
        v, omega = control_one(x_e, y_e, theta_e, ref_v, ref_omega, gains)
    return v, omega, math.hypot(x_e, y_e)
