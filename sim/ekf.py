"""The SITL rover's estimator start-up: how long until ArduRover's EKF uses GPS, and what it reports.

A real ArduRover (4.7 SITL) refuses arming and GUIDED until EKF3 has a GPS position, about 40 s
after boot; EKF_STATUS_REPORT's flags show the solution growing and "EKF3 IMU0 is using GPS"
announces the moment. Pure and on injected time.
"""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_READY_S = 40.0
"""About when ArduRover 4.7 SITL says "EKF3 IMU0 is using GPS" (measured: 42 s)."""
ATTITUDE_AFTER_S = 1.0
"""The attitude solution comes long before the position one (EKF3 aligns its tilt within a second)."""

# EKF_STATUS_FLAGS
ATTITUDE = 1
VELOCITY_HORIZ = 2
VELOCITY_VERT = 4
POS_HORIZ_REL = 8
POS_HORIZ_ABS = 16
POS_VERT_ABS = 32
CONST_POS_MODE = 128
PRED_POS_HORIZ_REL = 256
PRED_POS_HORIZ_ABS = 512
UNINITIALIZED = 1024
READY_FLAGS = (
    ATTITUDE | VELOCITY_HORIZ | VELOCITY_VERT | POS_HORIZ_REL | POS_HORIZ_ABS | POS_VERT_ABS | PRED_POS_HORIZ_REL
) | PRED_POS_HORIZ_ABS
"""0x33F (831): what ArduPilot reports once the EKF uses GPS."""
ALIGNING_FLAGS = ATTITUDE | VELOCITY_VERT | POS_VERT_ABS | CONST_POS_MODE
"""Attitude and height but no horizontal position yet: constant-position mode, as before GPS."""

READY_TEXTS = ("EKF3 IMU0 origin set", "EKF3 IMU0 is using GPS")
"""What AP_NavEKF3 says when it starts using GPS (the origin is set at the same moment)."""
ARM_REFUSED_TEXT = "Arm: AHRS: waiting for home"
PREARM_TEXT = "PreArm: AHRS: waiting for home"
PREARM_DISPLAY_PERIOD_S = 30.0
"""ArduPilot repeats the failing pre-arm check every 30 s while disarmed."""


@dataclass(frozen=True)
class EkfModel:
    """When the estimator of a rover booted at `boot_s` has an attitude and a GPS position."""

    boot_s: float
    ready_after_s: float = DEFAULT_READY_S

    def __post_init__(self) -> None:
        if not self.ready_after_s >= 0.0:
            raise ValueError(f"ready_after_s must be >= 0, got {self.ready_after_s!r}")

    def position_ok(self, now_s: float) -> bool:
        """The EKF uses GPS: arming, GUIDED and position telemetry are possible."""
        return now_s - self.boot_s >= self.ready_after_s

    def flags(self, now_s: float) -> int:
        """EKF_STATUS_REPORT.flags as of `now_s`."""
        if self.position_ok(now_s):
            return READY_FLAGS
        if now_s - self.boot_s >= min(ATTITUDE_AFTER_S, self.ready_after_s):
            return ALIGNING_FLAGS
        return UNINITIALIZED

    def variances(self, now_s: float) -> tuple[float, float, float, float, float]:
        """velocity, horizontal position, vertical position, compass, terrain (test ratios)."""
        if self.position_ok(now_s):
            return 0.02, 0.01, 0.01, 0.01, 0.0
        return 0.0, 0.0, 0.1, 0.05, 0.0
