"""A real vehicle's response to (v, ω) commands, and how a controller undoes it.

The model: a command acts `dead_time_s` after it is sent, and the vehicle's speed and turn rate then
follow it through first-order lags (`speed_lag_s`, `turn_lag_s`): `fleet sitl`'s rover exactly. ArduRover
4.7's SITL rover nearly (docs/ardurover.md): about 0.1 s of dead time and its turn rate 0.03 s behind, but
its speed slew-limited (`ATC_ACCEL_MAX`) rather than lagging, so for it only the dead time is modelled.

Two pieces undo it, both exact for the model:
- `predict_one`, a Smith predictor: where the vehicle will be when a command sent now acts, from its
  measured pose and speeds and the commands already on their way. The law C steers that pose onto the
  virtual leader at the same instant, so the loop behaves as the ideal one shifted by the dead time.
- `lag_inverse_one`: the command that makes a first-order lag put out the law's (v, ω), u = c + τ ċ.

With every time constant 0 neither changes anything: the law is the paper's.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from fleet.core.unicycle import arc_one

PREDICTION_STEP_S = 0.01
"""The predictor's integration step: its error at 1 m/s and 2 rad/s is below a millimetre over 0.3 s."""


@dataclass(frozen=True)
class VehicleModel:
    dead_time_s: float = 0.0
    speed_lag_s: float = 0.0
    turn_lag_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("dead_time_s", "speed_lag_s", "turn_lag_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0 (got {value})")

    @property
    def ideal(self) -> bool:
        return self.dead_time_s == 0.0 and self.speed_lag_s == 0.0 and self.turn_lag_s == 0.0


def _follow(value: float, target: float, dt_s: float, lag_s: float) -> float:
    if lag_s <= 0.0:
        return target
    return value + (target - value) * (1.0 - math.exp(-dt_s / lag_s))


def predict_one(
    pose: tuple[float, float, float, float, float],
    pose_t_s: float,
    until_s: float,
    sent: Iterable[tuple[float, float, float]],
    model: VehicleModel,
) -> tuple[float, float, float]:
    """The vehicle's (x, y, θ) at `until_s`, from its measured (x, y, θ, v, ω) at `pose_t_s` and the commands
    `sent` as (sent at, v, ω) in the order sent: each acts from its time + the dead time. Until the first of
    them acts, the vehicle's measured speeds stand for the command acting (one sent earlier, not given)."""
    x, y, theta, v, omega = pose
    commands = [(t_s + model.dead_time_s, cv, cw) for t_s, cv, cw in sent]
    acting = 0
    command = (v, omega)  # until one of `sent` acts, the vehicle's own speeds stand for the command acting
    for k, (acts_s, cv, cw) in enumerate(commands):
        if acts_s <= pose_t_s:
            command, acting = (cv, cw), k + 1
    t = pose_t_s
    while t < until_s - 1e-9:
        next_s = until_s
        if acting < len(commands):
            next_s = min(next_s, max(commands[acting][0], t))
        dt = min(PREDICTION_STEP_S, next_s - t) if next_s > t else 0.0
        if dt > 0.0:
            v_next = _follow(v, command[0], dt, model.speed_lag_s)
            omega_next = _follow(omega, command[1], dt, model.turn_lag_s)
            v_mean = 0.5 * (v + v_next) if model.speed_lag_s > 0.0 else v_next  # without a lag: a step
            omega_mean = 0.5 * (omega + omega_next) if model.turn_lag_s > 0.0 else omega_next
            x, y, theta = arc_one(x, y, theta, v_mean, omega_mean, dt)
            v, omega = v_next, omega_next
            t += dt
        while acting < len(commands) and commands[acting][0] <= t + 1e-9:
            command = commands[acting][1:]
            acting += 1
    return x, y, theta


def lag_inverse_one(
    law: tuple[float, float],
    previous: tuple[float, float],
    dt_s: float,
    model: VehicleModel,
    cap: tuple[float, float],
) -> tuple[float, float]:
    """The command (v, ω) whose lagged response is the law's `law`, given the law's `previous` output `dt_s`
    before: c + τ (c − c_prev)/dt per channel, the added term bounded by `cap` (a law whose output jumps,
    as when a robot switches reference, must not kick its vehicle)."""
    v, omega = law
    if dt_s <= 0.0:
        return v, omega
    dv = min(max(model.speed_lag_s * (v - previous[0]) / dt_s, -cap[0]), cap[0])
    dw = min(max(model.turn_lag_s * (omega - previous[1]) / dt_s, -cap[1]), cap[1])
    return v + dv, omega + dw
