"""A vehicle's pose in the fleet frame, put together from the telemetry messages as they arrive.

Position: LOCAL_POSITION_NED plus the vehicle's GPS_GLOBAL_ORIGIN once that origin is known
(every vehicle has its own origin; its offset from the fleet datum places it), because the local
solution comes at the requested rate in float metres; GLOBAL_POSITION_INT (1e-7°, ≈1 cm steps)
until then, so a vehicle is placed even if it never tells its origin. Heading and turn rate come
from ATTITUDE, forward speed from the position message's velocity projected on the heading, and the course
(that velocity's direction) once the vehicle moves.
A pose is stamped with the arrival time of its position message (the clock is the caller's):
no boot-time offset estimation, so a pose is late by the link's latency, which the agent's
extrapolation absorbs. Pure: the caller passes decoded values and times.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bridges.mavlink.frames import Datum, forward_speed, ned_to_enu, yaw_rate_to_omega, yaw_to_theta
from fleet.contract.bridge import MeasuredPose

COURSE_MIN_SPEED_MPS = 0.2
"""Below this speed over ground the velocity's direction is the estimator's noise, not a course."""


@dataclass(frozen=True)
class Origin:
    lat_deg: float
    lon_deg: float


class PoseTracker:
    """The newest fleet-frame pose of one vehicle."""

    def __init__(self, datum: Datum) -> None:
        self.datum = datum
        self.origin: Origin | None = None
        self.source = ""
        """Which message placed the latest pose: "local" or "global"."""
        self._theta_rad: float | None = None
        self._omega_radps = 0.0
        self._pose: MeasuredPose | None = None

    def on_origin(self, lat_deg: float, lon_deg: float) -> None:
        self.origin = Origin(lat_deg, lon_deg)

    def on_attitude(self, t_s: float, yaw_rad: float, yawspeed_radps: float) -> None:
        self._theta_rad = yaw_to_theta(yaw_rad)
        self._omega_radps = yaw_rate_to_omega(yawspeed_radps)

    def on_local_position(self, t_s: float, north_m: float, east_m: float, vn_mps: float, ve_mps: float) -> None:
        if self.origin is None:
            return
        x_m, y_m = self.datum.local_to_fleet(self.origin.lat_deg, self.origin.lon_deg, north_m, east_m)
        self._place(t_s, x_m, y_m, *ned_to_enu(vn_mps, ve_mps), "local")

    def on_global_position(self, t_s: float, lat_deg: float, lon_deg: float, vn_mps: float, ve_mps: float) -> None:
        if self.origin is not None:
            return  # the local solution places the vehicle once its origin is known
        x_m, y_m = self.datum.to_enu(lat_deg, lon_deg)
        self._place(t_s, x_m, y_m, *ned_to_enu(vn_mps, ve_mps), "global")

    def _place(self, t_s: float, x_m: float, y_m: float, vx_mps: float, vy_mps: float, source: str) -> None:
        if self._theta_rad is None:
            return  # no heading yet: not a pose
        theta = self._theta_rad
        v = forward_speed(vx_mps, vy_mps, theta)
        if not all(math.isfinite(value) for value in (x_m, y_m, theta, v, self._omega_radps)):
            return
        course = None
        if math.hypot(vx_mps, vy_mps) >= COURSE_MIN_SPEED_MPS:
            course = math.atan2(vy_mps, vx_mps) if v >= 0.0 else math.atan2(-vy_mps, -vx_mps)  # reversing: its back
        self._pose = MeasuredPose(t_s, x_m, y_m, theta, v, self._omega_radps, course)
        self.source = source

    def pose(self) -> MeasuredPose | None:
        return self._pose
