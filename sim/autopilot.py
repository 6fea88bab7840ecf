"""The SITL rover's autopilot: ArduPilot Rover's modes, arming and GUIDED targets, on injected time.

No sockets, no MAVLink encoding: `sim.dispatch` turns messages into calls here and
`sim.telemetry` this state into messages. Numbers that the wire shares (custom modes, MAV_RESULT,
MAV_SEVERITY, POSITION_TARGET_TYPEMASK bits, MAV_FRAME) keep their MAVLink values so the shell
passes them through unchanged. The semantics are ArduPilot Rover's, as checked on the real autopilot:
velocity targets count only armed in GUIDED, a target older than 3 s stops the rover once with a
warning, position targets (`sim.guidance`) are driven to and held without a timeout, arming and
GUIDED wait for the estimator (`sim.ekf`), and the vehicle itself is `fleet.core.unicycle`'s
unicycle (ENU, fleet frame) stepped at a fixed rate.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from fleet.core.angles import wrap_pi
from fleet.core.unicycle import VehicleLimits, VehicleState, step
from sim import ekf
from sim.guidance import PositionTarget, Steering, steer_to

TARGET_TIMEOUT_S = 3.0
"""Rover/mode_guided.cpp: no target for this long and GUIDED stops the vehicle."""
FORCE_MAGIC = 21196
"""param2 of MAV_CMD_COMPONENT_ARM_DISARM that skips the arming (or disarming) checks."""
HEADING_GAIN_PER_S = 2.0
"""Turn rate per radian of heading error when a target gives a heading instead of a turn rate."""
INIT_S = 2.3
"""ArduRover 4.7 SITL reports INITIALISING for 2.27 s from its boot (its first connection), then
INITIAL_MODE (measured: bench/ardurover.py's notes in docs/ardurover.md)."""
MAX_CATCH_UP_S = 2.0
"""After a longer stall (a suspended process) the physics skips ahead instead of replaying it."""


class Mode(IntEnum):
    """Rover/mode.h custom mode numbers."""

    MANUAL = 0
    ACRO = 1
    STEERING = 3
    HOLD = 4
    LOITER = 5
    FOLLOW = 6
    SIMPLE = 7
    DOCK = 8
    CIRCLE = 9
    AUTO = 10
    RTL = 11
    SMART_RTL = 12
    GUIDED = 15
    INITIALISING = 16


SIMULATED_MODES = frozenset({Mode.MANUAL, Mode.HOLD, Mode.GUIDED})
"""Modes this rover can enter; the others exist in Rover but need a mission, RC or a home to chase."""


class Result(IntEnum):
    """MAV_RESULT values."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class Severity(IntEnum):
    """MAV_SEVERITY values."""

    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6


class Frame(IntEnum):
    """The MAV_FRAME values Rover accepts in SET_POSITION_TARGET_LOCAL_NED."""

    LOCAL_NED = 1
    LOCAL_OFFSET_NED = 7
    BODY_NED = 8
    BODY_OFFSET_NED = 9


# POSITION_TARGET_TYPEMASK bits
IGNORE_POSITION = 0x007
IGNORE_VX = 0x008
IGNORE_VY = 0x010
IGNORE_ACCEL = 0x1C0
IGNORE_YAW = 0x400
IGNORE_YAW_RATE = 0x800
VELOCITY_AND_YAW_RATE_MASK = 1511
"""0x05E7: use vx, vy and yaw_rate; the mask a v/ω bridge sends."""


@dataclass(frozen=True)
class StatusText:
    severity: Severity
    text: str


@dataclass(frozen=True)
class GuidedTarget:
    """What GUIDED is steering to: a speed (m/s, negative = reverse) with either a turn rate
    (ENU, rad/s, counter-clockwise) or a heading (ENU, rad)."""

    speed_mps: float
    omega_radps: float | None
    heading_rad: float | None
    received_s: float


@dataclass(frozen=True)
class RoverSettings:
    max_speed_mps: float = 2.0
    """WP_SPEED: targets are capped to it."""
    max_omega_radps: float = 2.0
    """ATC_STR_RAT_MAX."""
    max_accel_mps2: float = 2.0
    time_constant_s: float = 0.15
    turn_time_constant_s: float | None = None
    """The turn rate's own time constant; None: `time_constant_s`."""
    physics_hz: float = 100.0
    prearm_delay_s: float = 0.0
    initial_mode: Mode = Mode.MANUAL
    ekf_ready_s: float = ekf.DEFAULT_READY_S
    """Seconds after boot until the EKF uses GPS; arming and GUIDED are refused until then."""
    wp_radius_m: float = 2.0
    """WP_RADIUS: a position target counts as reached this close."""
    init_s: float = 0.0
    """Seconds in INITIALISING after boot (`[sitl] init_s`, ArduRover's INIT_S by default); 0: the rover
    boots straight into `initial_mode`."""
    dead_time_s: float = 0.0
    """A velocity target acts this long after it arrives (ArduRover's controllers: about 0.1 s)."""
    slip_rad: float = 0.0
    slip_rad_per_radps: float = 0.0
    """The course runs `slip_rad` + `slip_rad_per_radps` × ω to the left of the heading (ArduRover's skid-steered
    rover: about 1.5° and 2.5° per rad/s); the vehicle moves, and reports its velocity, along its course."""

    def __post_init__(self) -> None:
        for name in ("max_speed_mps", "max_omega_radps", "max_accel_mps2", "physics_hz", "wp_radius_m"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        turn_s = self.time_constant_s if self.turn_time_constant_s is None else self.turn_time_constant_s
        times = (self.time_constant_s, turn_s, self.prearm_delay_s, self.ekf_ready_s, self.init_s, self.dead_time_s)
        if min(times) < 0.0:
            raise ValueError(
                "time_constant_s, turn_time_constant_s, prearm_delay_s, ekf_ready_s, init_s and dead_time_s "
                "must be >= 0"
            )


class RoverAutopilot:
    """One rover's autopilot and vehicle. Every method takes the current time `now_s` (any
    monotonic clock, seconds); call `advance(now_s)` often to integrate the vehicle."""

    def __init__(self, start_pose_enu: tuple[float, float, float], settings: RoverSettings, now_s: float) -> None:
        x_m, y_m, theta_rad = start_pose_enu
        self.settings = settings
        self.boot_s = now_s
        self.mode = Mode.INITIALISING if settings.init_s > 0.0 else settings.initial_mode
        self.initialised = settings.init_s == 0.0
        """Past INITIALISING: the start-up has set `initial_mode`."""
        self.armed = False
        self.target: GuidedTarget | None = None
        self._arriving: deque[GuidedTarget] = deque()
        """Velocity targets taken but not acting yet (`dead_time_s`)."""
        self.goal: PositionTarget | None = None
        """A position target (ENU); it does not time out, and it is held once reached."""
        self.steering: Steering | None = None
        """The latest step toward `goal`, for NAV_CONTROLLER_OUTPUT."""
        self.ekf = ekf.EkfModel(now_s, settings.ekf_ready_s)
        self._ekf_announced = False
        self._next_prearm_text_s = now_s + ekf.PREARM_DISPLAY_PERIOD_S / 2.0
        self.vehicle = VehicleState.at(np.array([x_m]), np.array([y_m]), np.array([theta_rad]))
        self._physics_s = now_s
        self._limits = self._vehicle_limits()
        self._texts: list[StatusText] = []
        self.commanded_mps = 0.0
        self.commanded_radps = 0.0

    # ----- what the shell reports ---------------------------------------------------------------
    @property
    def pose_enu(self) -> tuple[float, float, float]:
        return float(self.vehicle.x_m[0]), float(self.vehicle.y_m[0]), float(self.vehicle.theta_rad[0])

    @property
    def speed_mps(self) -> float:
        return float(self.vehicle.v_mps[0])

    @property
    def slip_rad(self) -> float:
        """How far left of its heading the vehicle moves now."""
        s = self.settings
        return s.slip_rad + s.slip_rad_per_radps * float(self.vehicle.omega_radps[0])

    @property
    def omega_radps(self) -> float:
        """Actual turn rate, ENU (counter-clockwise positive)."""
        return float(self.vehicle.omega_radps[0])

    def time_boot_ms(self, now_s: float) -> int:
        return max(0, int((now_s - self.boot_s) * 1000.0)) & 0xFFFFFFFF

    def prearm_ok(self, now_s: float) -> bool:
        """Every pre-arm check passes: the estimator uses GPS and the configured delay is over."""
        return self.ekf.position_ok(now_s) and now_s - self.boot_s >= self.settings.prearm_delay_s

    def drain_texts(self) -> list[StatusText]:
        """STATUSTEXTs raised since the last call, oldest first; every link gets them."""
        texts, self._texts = self._texts, []
        return texts

    def boot(self, now_s: float) -> None:
        """Start (again) from power-on at `now_s`: ArduPilot's SITL waits for its first connection
        before it boots, so the start-up runs from there."""
        self.boot_s = now_s
        self.ekf = ekf.EkfModel(now_s, self.settings.ekf_ready_s)
        self._next_prearm_text_s = now_s + ekf.PREARM_DISPLAY_PERIOD_S / 2.0
        self._ekf_announced = False
        self._physics_s = now_s
        if not self.initialised:
            self.mode = Mode.INITIALISING

    # ----- commands -----------------------------------------------------------------------------
    def arm(self, now_s: float, force: bool = False) -> Result:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 1: refused (FAILED, with a PreArm text) until
        the estimator is ready, unless forced; arming an armed rover is accepted."""
        if self.armed:
            return Result.ACCEPTED
        if not self.initialised:
            self._say(Severity.CRITICAL, "Arm: System not initialised")
            return Result.FAILED
        if not force and not self.ekf.position_ok(now_s):
            self._say(Severity.CRITICAL, ekf.ARM_REFUSED_TEXT)
            return Result.FAILED
        if not force and not self.prearm_ok(now_s):
            self._say(Severity.CRITICAL, "PreArm: AHRS: waiting for home")
            return Result.FAILED
        self.armed = True
        self._say(Severity.INFO, "Throttle armed")
        return Result.ACCEPTED

    def disarm(self, now_s: float, force: bool = False) -> Result:
        if not self.armed:
            return Result.ACCEPTED
        self.armed = False
        self._drop_targets()
        self.goal = None
        self._say(Severity.INFO, "Throttle disarmed")
        return Result.ACCEPTED

    def set_mode(self, custom_mode: int, now_s: float) -> Result:
        """A custom mode number; unknown or not simulated modes fail like Rover's set_mode."""
        try:
            mode = Mode(custom_mode)
        except ValueError:
            self._say(Severity.WARNING, f"No such mode {custom_mode}")
            return Result.FAILED
        starting = not self.initialised  # Rover checks nothing while disarmed; its start-up ends in INITIAL_MODE
        if mode not in SIMULATED_MODES or (mode == Mode.GUIDED and not starting and not self.ekf.position_ok(now_s)):
            self._say(Severity.WARNING, "Flight mode change failed")  # GUIDED needs a position
            return Result.FAILED
        if mode != self.mode:
            self.mode = mode
            self._drop_targets()  # GUIDED starts by holding where it is
            self.goal = None
        return Result.ACCEPTED

    def set_goal(self, now_s: float, x_m: float, y_m: float, speed_mps: float | None = None) -> bool:
        """Drive to (x_m, y_m) ENU and stop within WP_RADIUS (DO_REPOSITION, a guided mission item,
        a position target); False unless in GUIDED. Taken while disarmed, driven once armed."""
        if self.mode != Mode.GUIDED or not (math.isfinite(x_m) and math.isfinite(y_m)):
            return False
        if speed_mps is not None and not (math.isfinite(speed_mps) and speed_mps > 0.0):
            speed_mps = None
        self.goal = PositionTarget(x_m, y_m, speed_mps)
        self._drop_targets()
        self.steering = None
        return True

    def set_wp_radius(self, radius_m: float) -> None:
        """WP_RADIUS changed by PARAM_SET."""
        if math.isfinite(radius_m) and radius_m > 0.0:
            self.settings = RoverSettings(**{**self.settings.__dict__, "wp_radius_m": radius_m})

    def set_position_target(
        self,
        now_s: float,
        frame: int,
        type_mask: int,
        vx_mps: float,
        vy_mps: float,
        yaw_rad: float,
        yaw_rate_radps: float,
        north_m: float = 0.0,
        east_m: float = 0.0,
    ) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED, never acknowledged. Positions, velocities and yaw are NED
        (yaw_rate positive clockwise). Returns whether it became the GUIDED target."""
        if frame not in Frame._value2member_map_:
            return False
        use_position = (type_mask & IGNORE_POSITION) != IGNORE_POSITION
        if use_position:
            return self._position_target(now_s, frame, type_mask, north_m, east_m, vx_mps, vy_mps)
        if self.mode != Mode.GUIDED or not self.armed:
            return False
        use_velocity = not type_mask & (IGNORE_VX | IGNORE_VY)  # either ignore bit drops the velocity
        accel_ignored = bool(type_mask & IGNORE_ACCEL)  # every accel bit clear: rejected
        use_yaw = not type_mask & IGNORE_YAW
        use_yaw_rate = not type_mask & IGNORE_YAW_RATE
        if use_position or not accel_ignored:
            return False  # accelerations Rover rejects
        _, _, theta = self.pose_enu
        speed, heading = 0.0, None
        if use_velocity:
            speed = min(math.hypot(vx_mps, vy_mps), self._limits.max_speed_mps)
            course_ned = math.atan2(vy_mps, vx_mps)
            if frame in (Frame.BODY_NED, Frame.BODY_OFFSET_NED):
                heading = wrap_pi(theta - course_ned)
            else:
                heading = wrap_pi(math.pi / 2.0 - course_ned)
            if (use_yaw or use_yaw_rate) and vx_mps < 0.0:
                speed = -speed  # Rover drives backwards when vx is negative and yaw is given
        if use_yaw and not use_yaw_rate:
            heading = wrap_pi(math.pi / 2.0 - yaw_rad)
            if frame in (Frame.BODY_NED, Frame.BODY_OFFSET_NED):
                heading = wrap_pi(theta - yaw_rad)
        if use_yaw_rate and not use_yaw:
            self._aim(GuidedTarget(speed, -yaw_rate_radps, None, now_s))
        elif use_velocity or use_yaw:
            if use_yaw and use_yaw_rate:
                return False  # yaw and yaw rate together: not a combination Rover takes
            self._aim(GuidedTarget(speed, None, heading, now_s))
        else:
            return False
        self.goal = None
        return True

    def _position_target(
        self, now_s: float, frame: int, type_mask: int, north_m: float, east_m: float, vx_mps: float, vy_mps: float
    ) -> bool:
        """A position (and optionally a speed, the norm of the velocity) to drive to. Like Rover,
        the point is from the EKF origin (LOCAL_NED), from the vehicle (LOCAL_OFFSET_NED) or from
        the vehicle turned by its heading (BODY_NED, BODY_OFFSET_NED); accelerations, yaw and yaw
        rate must be ignored."""
        if (type_mask & IGNORE_ACCEL) != IGNORE_ACCEL or not type_mask & IGNORE_YAW or not type_mask & IGNORE_YAW_RATE:
            return False
        x_m, y_m, theta = self.pose_enu
        if frame == Frame.LOCAL_NED:
            x_m, y_m = east_m, north_m
        elif frame == Frame.LOCAL_OFFSET_NED:
            x_m, y_m = x_m + east_m, y_m + north_m
        else:  # body frames: x forward, y right
            yaw_ned = math.pi / 2.0 - theta
            ne_north = north_m * math.cos(yaw_ned) - east_m * math.sin(yaw_ned)
            ne_east = north_m * math.sin(yaw_ned) + east_m * math.cos(yaw_ned)
            x_m, y_m = x_m + ne_east, y_m + ne_north
        use_velocity = not type_mask & (IGNORE_VX | IGNORE_VY)
        speed = math.hypot(vx_mps, vy_mps) if use_velocity else None
        return self.set_goal(now_s, x_m, y_m, speed)

    def set_limits(self, max_speed_mps: float | None = None, max_omega_radps: float | None = None) -> None:
        """WP_SPEED / ATC_STR_RAT_MAX changed by PARAM_SET."""
        changes = {}
        if max_speed_mps is not None and max_speed_mps > 0.0:
            changes["max_speed_mps"] = max_speed_mps
        if max_omega_radps is not None and max_omega_radps > 0.0:
            changes["max_omega_radps"] = max_omega_radps
        if changes:
            self.settings = RoverSettings(**{**self.settings.__dict__, **changes})
            self._limits = self._vehicle_limits()

    # ----- time ---------------------------------------------------------------------------------
    def advance(self, now_s: float) -> None:
        """Integrate the vehicle up to `now_s` in fixed steps of 1 / physics_hz."""
        if not self.initialised and now_s - self.boot_s >= self.settings.init_s:
            self.initialised = True  # whatever mode was asked for during the start-up, it ends here
            self.mode = self.settings.initial_mode
            self.goal = None
            self._drop_targets()
            self._say(Severity.INFO, "ArduPilot Ready")
        self._estimator_texts(now_s)
        dt_s = 1.0 / self.settings.physics_hz
        if now_s - self._physics_s > MAX_CATCH_UP_S:
            self._physics_s = now_s - MAX_CATCH_UP_S
        while self._physics_s + dt_s <= now_s:
            self._physics_s += dt_s
            v_mps, omega_radps = self._command(self._physics_s)
            self.commanded_mps, self.commanded_radps = v_mps, omega_radps
            step(self.vehicle, np.array([v_mps]), np.array([omega_radps]), dt_s, self._limits)
            slip = self.slip_rad
            if slip != 0.0:  # sideways by v sin(slip) over the step, as a skid-steered vehicle slides
                state = self.vehicle
                lateral = float(state.v_mps[0]) * math.sin(slip) * dt_s
                theta = float(state.theta_rad[0])
                state.x_m -= lateral * math.sin(theta)
                state.y_m += lateral * math.cos(theta)

    def _estimator_texts(self, now_s: float) -> None:
        """ "EKF3 IMU0 is using GPS" once, and the failing pre-arm check every 30 s until then."""
        if self._ekf_announced:
            return
        if self.ekf.position_ok(now_s):
            self._ekf_announced = True
            for text in ekf.READY_TEXTS:
                self._say(Severity.INFO, text)
        elif now_s >= self._next_prearm_text_s and not self.armed:
            self._next_prearm_text_s = now_s + ekf.PREARM_DISPLAY_PERIOD_S
            self._say(Severity.CRITICAL, ekf.PREARM_TEXT)

    def _aim(self, target: GuidedTarget) -> None:
        if self.settings.dead_time_s > 0.0:
            self._arriving.append(target)
        else:
            self.target = target

    def _drop_targets(self) -> None:
        self.target = None
        self._arriving.clear()

    def _command(self, t_s: float) -> tuple[float, float]:
        arriving = self._arriving
        while arriving and arriving[0].received_s + self.settings.dead_time_s <= t_s:
            self.target = arriving.popleft()
        if self.mode == Mode.GUIDED and self.goal is not None:
            s = self.settings
            steering = steer_to(
                self.pose_enu, self.goal, s.max_speed_mps, s.wp_radius_m, s.max_accel_mps2, s.max_omega_radps
            )
            if self.steering is not None and self.steering.reached:  # Rover holds once it has arrived
                steering = Steering(0.0, 0.0, steering.distance_m, steering.bearing_rad, True)
            self.steering = steering
            if not self.armed:
                return 0.0, 0.0
            return steering.speed_mps, steering.omega_radps
        if not self.armed or self.mode != Mode.GUIDED or self.target is None:
            return 0.0, 0.0
        if t_s - self.target.received_s > TARGET_TIMEOUT_S:
            self.target = None
            self._say(Severity.WARNING, "target not received last 3secs, stopping")
            return 0.0, 0.0
        target = self.target
        if target.omega_radps is not None:
            omega = target.omega_radps
        elif target.heading_rad is not None:
            omega = HEADING_GAIN_PER_S * wrap_pi(target.heading_rad - self.pose_enu[2])
        else:
            omega = 0.0
        return target.speed_mps, omega

    def _vehicle_limits(self) -> VehicleLimits:
        s = self.settings
        return VehicleLimits(
            s.max_speed_mps, s.max_omega_radps, s.max_accel_mps2, s.time_constant_s, s.turn_time_constant_s
        )

    def _say(self, severity: Severity, text: str) -> None:
        self._texts.append(StatusText(severity, text))
