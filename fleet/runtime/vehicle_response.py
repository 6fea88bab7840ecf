"""Compensation of a real vehicle's response in the control step: a slow trim and a model of it, off by default.

The law C (fleet.core.tracking) assumes a unicycle that moves as commanded, at once. ArduRover measured
(docs/ardurover.md) does not quite: its estimated position moves about 2 % faster and turns about 3 %
faster than its own speed and turn-rate readings, and a little to one side of its heading, so on a circle
the law settles 2 to 4 cm off its slot (a bias, not noise); and it answers a command about 0.1 s late.
- `[bridge] trim_s` adds to (v, ω) the integral of what the law's feedback asks (K_x times the robot's
  own along-track error, K_y v̄ times its cross-track error) over that time constant, which takes any
  constant mismatch of speed, turn rate or heading to zero. It learns only from plain tracking of a
  steady reference: not while the robot holds, the safety filter acts or the reference speeds up or turns
  harder (a formation change).
- `[bridge] lead_s` (the vehicle's dead time), `speed_lag_s` and `turn_lag_s` (its lags) model the response
  (fleet.core.vehicle_model): the step steers the pose the vehicle will have when its command acts (the
  commands on their way included) onto the virtual leader of that instant, and undoes the lags.
With all of them 0 (the default) the law is the paper's, untouched.
"""

from __future__ import annotations

import math
from collections import deque

from fleet.contract.bridge import MeasuredPose
from fleet.core.tracking import Gains, tracking_error_one
from fleet.core.unicycle import arc_one
from fleet.core.vehicle_model import VehicleModel, lag_inverse_one, predict_one

MAX_STEP_S = 0.2
"""A longer gap between two steps (a stall) counts as this long in the trim's integral, and ends the lag's
inverse (the law's rate of change over it means nothing)."""
TRIM_FRACTION = 0.1
"""The trim never exceeds this fraction of the robot's speed and turn-rate limits."""
STEADY_ACCEL_MPS2 = 0.02
STEADY_ANGULAR_ACCEL_RADPS2 = 0.005
"""The trim learns only while the reference's speed and turn rate change slower than these: what a robot
lags by through a formation change is no steady mismatch, and learnt it would bias the robot after."""
INVERSE_FRACTION = 0.25
"""The lag's inverse adds at most this fraction of the robot's speed and turn-rate limits."""
MAX_POSE_AGE_S = 0.5
"""A pose older than this is predicted from this long ago (as `control.extrapolated_pose` caps it)."""
SENT_KEPT = 64
"""Commands kept for the prediction: 3 s of a 20 Hz loop, far more than any dead time it serves."""


class VehicleResponse:
    """One robot's trim integrals, the commands it has sent and the law's last output, its model fixed."""

    def __init__(
        self,
        trim_s: float,
        lead_s: float,
        max_speed_mps: float,
        max_omega_radps: float,
        speed_lag_s: float = 0.0,
        turn_lag_s: float = 0.0,
        gains: Gains | None = None,
    ) -> None:
        self.trim_s = trim_s
        self.gains = gains or Gains()
        """The law's gains: the trim integrates what the law's feedback asks (K_x x_e, K_y v̄ y_e), so that
        `trim_s` is the time its learning takes whatever the gains."""
        self.lead_s = lead_s
        self.model = VehicleModel(lead_s, speed_lag_s, turn_lag_s)
        self.max_v = TRIM_FRACTION * max_speed_mps
        self.max_omega = TRIM_FRACTION * max_omega_radps
        self.inverse_cap = (INVERSE_FRACTION * max_speed_mps, INVERSE_FRACTION * max_omega_radps)
        self.v_mps = 0.0
        self.omega_radps = 0.0
        """The trims added to the law's command, m/s and rad/s."""
        self._last_s: float | None = None
        self._last_reference: tuple[float, float] = (0.0, 0.0)
        """The reference's v̄ and ω̄ at the last trim."""
        self._sent: deque[tuple[float, float, float]] = deque(maxlen=SENT_KEPT)
        self._law: tuple[float, float, float] | None = None
        """The law's last (v, ω) before the lag's inverse, and when."""

    @property
    def models(self) -> bool:
        """Whether the step steers through the vehicle model (a dead time or a lag configured)."""
        return not self.model.ideal

    def ahead(
        self, reference: tuple[float, float, float, float, float], point: tuple[float, float, float, float] | None
    ) -> tuple[float, float, float, float, float]:
        """The reference (x, y, θ, v̄, ω̄) `lead_s` ahead: at the constant acceleration of its point (vx, vy, ax,
        ay) when given, so that a formation change's speeding up and turning is anticipated; else along its arc.
        For a reference of the robot's own making (the leader's); a follower's is built again at that time."""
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

    def predicted_pose(self, pose: MeasuredPose, now_s: float) -> tuple[float, float, float]:
        """Where the vehicle will be `lead_s` after now: from its measured pose and speeds through the commands
        it has been sent."""
        since_s = max(min(pose.t_s, now_s), now_s - MAX_POSE_AGE_S)
        measured = (pose.x_m, pose.y_m, pose.theta_rad, pose.v_mps, pose.omega_radps)
        return predict_one(measured, since_s, now_s + self.lead_s, self._sent, self.model)

    def undo_lag(self, now_s: float, v_mps: float, omega_radps: float) -> tuple[float, float]:
        """The command that the vehicle's lags turn into the law's (v, ω)."""
        law = self._law
        self._law = (now_s, v_mps, omega_radps)
        if law is None or not 0.0 < now_s - law[0] <= MAX_STEP_S:
            return v_mps, omega_radps
        return lag_inverse_one((v_mps, omega_radps), law[1:], now_s - law[0], self.model, self.inverse_cap)

    def sent(self, now_s: float, v_mps: float, omega_radps: float) -> None:
        """The command the vehicle was sent (after the safety filter): the prediction counts it."""
        if self.models:
            self._sent.append((now_s, v_mps, omega_radps))

    def held(self) -> None:
        """The robot was stopped without the law: the commands on their way and the law's last output no longer
        describe it (the prediction then starts from the vehicle's own speeds)."""
        self._sent.clear()
        self._law = None

    def trim(
        self,
        now_s: float,
        pose: tuple[float, float, float],
        reference: tuple[float, float, float, float, float],
        learn: bool,
    ) -> tuple[float, float]:
        """The trims to add this step; they integrate the robot-frame error only when `learn`, and while the
        reference moves steadily."""
        if self.trim_s <= 0.0:
            return 0.0, 0.0
        dt = 0.0 if self._last_s is None else min(max(now_s - self._last_s, 0.0), MAX_STEP_S)
        self._last_s = now_s
        last_v, last_omega = self._last_reference
        self._last_reference = (reference[3], reference[4])
        steady = abs(reference[3] - last_v) <= STEADY_ACCEL_MPS2 * dt
        steady = steady and abs(reference[4] - last_omega) <= STEADY_ANGULAR_ACCEL_RADPS2 * dt
        if learn and steady and dt > 0.0:
            x_e, y_e, _ = tracking_error_one(*pose, *reference[:3])
            self.v_mps = min(max(self.v_mps + self.gains.kx * x_e * dt / self.trim_s, -self.max_v), self.max_v)
            step = self.gains.ky * reference[3] * y_e * dt / self.trim_s
            self.omega_radps = min(max(self.omega_radps + step, -self.max_omega), self.max_omega)
        return self.v_mps, self.omega_radps
