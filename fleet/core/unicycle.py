"""The simulated vehicle: a unicycle with speed and turn-rate limits, vectorised over robots.

Commands are held constant over a step (zero-order hold) and the unicycle is integrated
exactly along its arc, so the result does not depend on how finely time is cut. An optional
first-order response (`time_constant_s`) and acceleration limit make a vehicle that lags its
commands the way a real rover does; the ideal model has neither.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleet.core.angles import TWO_PI, wrap_angle
from fleet.core.arrays import Array


@dataclass(frozen=True)
class VehicleLimits:
    max_speed_mps: float = 2.0
    max_omega_radps: float = 2.0
    max_accel_mps2: float = float("inf")
    time_constant_s: float = 0.0
    """First-order response of speed (and of turn rate, unless `turn_time_constant_s` says otherwise)."""
    turn_time_constant_s: float | None = None
    """The turn rate's own first-order response (ArduRover's is a fifth of its speed's); None: `time_constant_s`."""

    @property
    def turn_lag_s(self) -> float:
        return self.time_constant_s if self.turn_time_constant_s is None else self.turn_time_constant_s


@dataclass
class VehicleState:
    """Poses and actual velocities of N vehicles, each an array of shape (N,)."""

    x_m: Array
    y_m: Array
    theta_rad: Array
    v_mps: Array
    omega_radps: Array

    @classmethod
    def at(cls, x_m: Array, y_m: Array, theta_rad: Array) -> VehicleState:
        x = np.atleast_1d(np.asarray(x_m, dtype=np.float64)).copy()
        return cls(
            x,
            np.atleast_1d(np.asarray(y_m, dtype=np.float64)).copy(),
            np.atleast_1d(np.asarray(theta_rad, dtype=np.float64)).copy(),
            np.zeros_like(x),
            np.zeros_like(x),
        )


def saturate(v_mps: Array, omega_radps: Array, limits: VehicleLimits) -> tuple[Array, Array]:
    return (
        np.clip(v_mps, -limits.max_speed_mps, limits.max_speed_mps),
        np.clip(omega_radps, -limits.max_omega_radps, limits.max_omega_radps),
    )


def arc(x: Array, y: Array, theta: Array, v: Array, omega: Array, dt_s: float) -> tuple[Array, Array, Array]:
    """Exact unicycle motion over dt at constant v and ω.

    Along the arc the chord has length v·dt·sinc(ωdt/2) and the direction of the mid-way
    heading θ + ωdt/2 (v/ω·(sin θ₁ − sin θ₀) = v·dt·cos θ_mid·sin(ωdt/2)/(ωdt/2)), which
    also holds for a straight line, where sinc(0) = 1.
    """
    dtheta = omega * dt_s
    mid = theta + 0.5 * dtheta
    chord = v * dt_s * np.sinc(dtheta / (2.0 * np.pi))  # numpy's sinc(x) is sin(πx)/(πx)
    return x + chord * np.cos(mid), y + chord * np.sin(mid), theta + dtheta


def step(state: VehicleState, v_cmd_mps: Array, omega_cmd_radps: Array, dt_s: float, limits: VehicleLimits) -> None:
    """Advance `state` in place by dt under the given commands."""
    if dt_s <= 0.0:
        return
    if state.x_m.shape == (1,) and _one(v_cmd_mps) and _one(omega_cmd_radps):
        _step_one(state, float(np.asarray(v_cmd_mps).flat[0]), float(np.asarray(omega_cmd_radps).flat[0]), dt_s, limits)
        return
    v_target, omega_target = saturate(np.asarray(v_cmd_mps, float), np.asarray(omega_cmd_radps, float), limits)
    if limits.time_constant_s > 0.0:
        v_target = state.v_mps + (v_target - state.v_mps) * (1.0 - np.exp(-dt_s / limits.time_constant_s))
    if limits.turn_lag_s > 0.0:
        turn_blend = 1.0 - np.exp(-dt_s / limits.turn_lag_s)
        omega_target = state.omega_radps + (omega_target - state.omega_radps) * turn_blend
    if np.isfinite(limits.max_accel_mps2):
        dv_max = limits.max_accel_mps2 * dt_s
        v_target = state.v_mps + np.clip(v_target - state.v_mps, -dv_max, dv_max)
    state.x_m, state.y_m, state.theta_rad = arc(state.x_m, state.y_m, state.theta_rad, v_target, omega_target, dt_s)
    state.theta_rad = wrap_angle(state.theta_rad)
    state.v_mps, state.omega_radps = v_target, omega_target


def arc_one(
    x_m: float, y_m: float, theta_rad: float, v_mps: float, omega_radps: float, dt_s: float
) -> tuple[float, float, float]:
    """`arc` for one vehicle in plain floats (numpy costs about a microsecond a call on one number):
    the same chord along the mid-way heading, with sin(u)/u for numpy's sinc."""
    dtheta = omega_radps * dt_s
    mid = theta_rad + 0.5 * dtheta
    half = 0.5 * dtheta
    chord = v_mps * dt_s * (math.sin(half) / half if half != 0.0 else 1.0)
    return x_m + chord * math.cos(mid), y_m + chord * math.sin(mid), theta_rad + dtheta


def _one(command: Array | float) -> bool:
    return isinstance(command, float) or (isinstance(command, np.ndarray) and command.size == 1)


def _step_one(
    state: VehicleState, v_cmd_mps: float, omega_cmd_radps: float, dt_s: float, limits: VehicleLimits
) -> None:
    """`step` for one vehicle in plain floats, the same operations in the same order (a SimBridge or
    an autopilot steps one vehicle; numpy costs about a microsecond a call on one number)."""
    x, y, theta, v, omega = step_one(
        (
            float(state.x_m[0]),
            float(state.y_m[0]),
            float(state.theta_rad[0]),
            float(state.v_mps[0]),
            float(state.omega_radps[0]),
        ),
        v_cmd_mps,
        omega_cmd_radps,
        dt_s,
        limits,
    )
    state.x_m, state.y_m, state.theta_rad = np.array([x]), np.array([y]), np.array([theta])
    state.v_mps, state.omega_radps = np.array([v]), np.array([omega])


OneState = tuple[float, float, float, float, float]
"""One vehicle's (x_m, y_m, theta_rad, v_mps, omega_radps) in plain floats."""


def step_one(state: OneState, v_cmd_mps: float, omega_cmd_radps: float, dt_s: float, limits: VehicleLimits) -> OneState:
    """`step` of one vehicle held in plain floats (a SimBridge's): the new (x, y, θ, v, ω); the state
    unchanged for dt <= 0, as `step` leaves it."""
    if dt_s <= 0.0:
        return state
    x, y, theta, v_prev, omega_prev = state
    v_target = min(max(v_cmd_mps, -limits.max_speed_mps), limits.max_speed_mps)
    omega_target = min(max(omega_cmd_radps, -limits.max_omega_radps), limits.max_omega_radps)
    if limits.time_constant_s > 0.0:
        v_target = v_prev + (v_target - v_prev) * (1.0 - math.exp(-dt_s / limits.time_constant_s))
    if limits.turn_lag_s > 0.0:
        omega_target = omega_prev + (omega_target - omega_prev) * (1.0 - math.exp(-dt_s / limits.turn_lag_s))
    if math.isfinite(limits.max_accel_mps2):
        dv_max = limits.max_accel_mps2 * dt_s
        v_target = v_prev + min(max(v_target - v_prev, -dv_max), dv_max)
    x, y, theta = arc_one(x, y, theta, v_target, omega_target, dt_s)
    theta -= TWO_PI * math.floor((theta + math.pi) / TWO_PI)  # wrap_angle's own fold
    return x, y, theta, v_target, omega_target
