"""The SITL rover's telemetry: the messages it sends (heartbeat, status, estimator, positions,
attitude, navigation, RC and servos, parameters, home as mission item 0) built from the
autopilot's state, as ArduRover 4.7 does, and every client's rates until it asks otherwise (the
README's "The SITL rover" lists them).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fleet.core.angles import wrap_pi
from sim.autopilot import Frame, Mode, RoverAutopilot, Severity
from sim.endpoint import Client
from sim.faults import Faults
from sim.geo import offset_to_latlon
from sim.rover_params import ParamTable

ALTITUDE_AMSL_M = 584.0
"""ArduPilot SITL's default home altitude."""
FLIGHT_SW_VERSION = (4 << 24) | (7 << 16) | (0 << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)

DEFAULT_RATES_S: dict[int, float | None] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 1.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1.0,
    mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 1.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 1.0,
    # off until asked for
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: None,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: None,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: None,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: None,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: None,
    mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: None,
    mavlink.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: None,
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: None,
    mavlink.MAVLINK_MSG_ID_RC_CHANNELS: None,
    mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: None,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: None,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: None,
}
"""Every client's telemetry rates (seconds between messages; None: off) until it asks otherwise."""
POSITION_MESSAGES = frozenset(
    {
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
        mavlink.MAVLINK_MSG_ID_HOME_POSITION,
    }
)
"""Not sent until the EKF has a position (ArduPilot has no origin, home or location before)."""
AUTOPILOT_MODES = frozenset({Mode.AUTO, Mode.GUIDED, Mode.RTL, Mode.SMART_RTL, Mode.LOITER, Mode.FOLLOW})
"""Rover's modes whose HEARTBEAT carries MAV_MODE_FLAG_GUIDED_ENABLED (`is_autopilot_mode`)."""
MANUAL_INPUT_MODES = frozenset({Mode.MANUAL, Mode.ACRO, Mode.STEERING})
"""Rover's modes whose HEARTBEAT carries MAV_MODE_FLAG_MANUAL_INPUT_ENABLED (`has_manual_input`)."""
PWM_NEUTRAL = 1500
PWM_SPAN = 400


class Telemetry:
    """The messages a rover sends, built from its autopilot's state as of a given time."""

    def __init__(
        self,
        autopilot: RoverAutopilot,
        params: ParamTable,
        faults: Faults,
        datum_deg: tuple[float, float],
        uid_text: str,
        wall_clock: Callable[[], float],
    ) -> None:
        self.autopilot = autopilot
        self.params = params
        self.faults = faults
        self.datum_deg = datum_deg
        self.uid = zlib.crc32(uid_text.encode())
        self.wall_clock = wall_clock

    def heartbeat(self) -> Any:
        """As Rover's GCS_Mavlink.cpp: custom mode enabled, manual input or guided by mode, the
        armed bit; system status STANDBY in HOLD, ACTIVE otherwise (it follows the mode)."""
        ap = self.autopilot
        base_mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if ap.mode in MANUAL_INPUT_MODES:
            base_mode |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if ap.mode in AUTOPILOT_MODES:
            base_mode |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if ap.armed:
            base_mode |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        state = mavlink.MAV_STATE_STANDBY if ap.mode == Mode.HOLD else mavlink.MAV_STATE_ACTIVE
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base_mode, int(ap.mode), state, 3
        )

    def statustext(self, severity: Severity, text: str) -> Any:
        return mavlink.MAVLink_statustext_message(int(severity), text.encode()[:50], 0, 0)

    def param_value(self, index: int) -> Any:
        param = self.params.at(index)
        if param is None:
            raise IndexError(f"no parameter {index}")
        return mavlink.MAVLink_param_value_message(
            param.name.encode(), param.value, param.type, len(self.params), index
        )

    def home_position(self, client: Client) -> Any:
        lat, lon = self._latlon_e7(0.0, 0.0)
        return client.mav.home_position_encode(
            lat,
            lon,
            int(ALTITUDE_AMSL_M * 1000),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            int(self.wall_clock() * 1e6),
        )

    def home_item(self, client: Client, to: tuple[int, int], as_int: bool) -> Any:
        """Mission item 0, which ArduPilot keeps for home (a NAV_WAYPOINT in the global frame),
        for the ground station `to` (system, component)."""
        lat, lon = self._latlon_e7(0.0, 0.0)
        fields = (*to, 0, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0.0, 0.0, 0.0, 0.0)
        if as_int:
            return client.mav.mission_item_int_encode(*fields, lat, lon, ALTITUDE_AMSL_M)
        return client.mav.mission_item_encode(*fields, lat / 1e7, lon / 1e7, ALTITUDE_AMSL_M)

    def autopilot_version(self, client: Client) -> Any:
        return client.mav.autopilot_version_encode(
            CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, list(b"fleetsim"), [0] * 8, [0] * 8, 0, 0, self.uid
        )

    def message(self, client: Client, msg_id: int, now_s: float) -> Any | None:
        """The message `msg_id` as of now, or None for one this rover does not send."""
        ap = self.autopilot
        boot_ms = ap.time_boot_ms(now_s)
        mav = client.mav
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        if msg_id in POSITION_MESSAGES and not ap.ekf.position_ok(now_s):
            return None
        if msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            return self._sys_status(client, now_s)
        if msg_id == mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT:
            return mav.ekf_status_report_encode(ap.ekf.flags(now_s), *ap.ekf.variances(now_s))
        if msg_id == mavlink.MAVLINK_MSG_ID_MISSION_CURRENT:
            return mav.mission_current_encode(0, 0, mavlink.MISSION_STATE_NO_MISSION, 0)
        if msg_id == mavlink.MAVLINK_MSG_ID_RC_CHANNELS:
            return mav.rc_channels_encode(boot_ms, 16, *([PWM_NEUTRAL] * 8), *([0] * 10), 255)
        if msg_id == mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            left, right = self._skid_pwm()
            return mav.servo_output_raw_encode(int(now_s * 1e6) & 0xFFFFFFFF, 0, left, 0, right, 0, 0, 0, 0, 0)
        if msg_id == mavlink.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT:
            return self._nav_controller_output(client)
        if msg_id in (
            mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT,
            mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
        ):
            return self._position_target(client, msg_id, boot_ms)
        if msg_id == mavlink.MAVLINK_MSG_ID_SYSTEM_TIME:
            return mav.system_time_encode(int(self.wall_clock() * 1e6), boot_ms)
        if msg_id == mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            lat, lon = self._latlon_e7(0.0, 0.0)
            return mav.gps_global_origin_encode(lat, lon, int(ALTITUDE_AMSL_M * 1000), int(self.wall_clock() * 1e6))
        if msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            return self.home_position(client)
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self.autopilot_version(client)
        if msg_id == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, mavlink.MAV_LANDED_STATE_ON_GROUND)
        if msg_id == mavlink.MAVLINK_MSG_ID_BATTERY_STATUS:
            return mav.battery_status_encode(
                0,
                mavlink.MAV_BATTERY_FUNCTION_ALL,
                mavlink.MAV_BATTERY_TYPE_LIPO,
                32767,
                [12600] + [65535] * 9,
                -1,
                -1,
                -1,
                100,
            )
        north_m, east_m, vn_mps, ve_mps, yaw_rad, yawspeed = self._ned(noisy=True)
        heading_cdeg = round(math.degrees(yaw_rad) * 100.0) % 36000
        if msg_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return mav.local_position_ned_encode(boot_ms, north_m, east_m, 0.0, vn_mps, ve_mps, 0.0)
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            return mav.attitude_encode(boot_ms, 0.0, 0.0, yaw_rad, 0.0, 0.0, yawspeed)
        if msg_id in (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT):
            lat, lon = self._latlon_e7(north_m, east_m)
            alt_mm = int(ALTITUDE_AMSL_M * 1000)
            if msg_id == mavlink.MAVLINK_MSG_ID_GPS_RAW_INT:
                speed_cms = round(abs(ap.speed_mps) * 100)
                return mav.gps_raw_int_encode(
                    int(self.wall_clock() * 1e6),
                    mavlink.GPS_FIX_TYPE_3D_FIX,
                    lat,
                    lon,
                    alt_mm,
                    121,
                    200,
                    speed_cms,
                    heading_cdeg,
                    10,
                )
            return mav.global_position_int_encode(
                boot_ms, lat, lon, alt_mm, 0, round(vn_mps * 100), round(ve_mps * 100), 0, heading_cdeg
            )
        if msg_id == mavlink.MAVLINK_MSG_ID_VFR_HUD:
            throttle = int(min(100, abs(ap.commanded_mps) / ap.settings.max_speed_mps * 100))
            return mav.vfr_hud_encode(0.0, abs(ap.speed_mps), heading_cdeg // 100, throttle, ALTITUDE_AMSL_M, 0.0)
        return None

    def _sys_status(self, client: Client, now_s: float) -> Any:
        """Sensors present, enabled and healthy as ArduRover reports them: the geofence present and
        healthy (not enabled: FENCE_ENABLE 0), AHRS and the pre-arm check healthy once they pass."""
        ap = self.autopilot
        sensors = (
            mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
            | mavlink.MAV_SYS_STATUS_SENSOR_GPS
            | mavlink.MAV_SYS_STATUS_AHRS
            | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
            | mavlink.MAV_SYS_STATUS_PREARM_CHECK
        )
        present = sensors | mavlink.MAV_SYS_STATUS_GEOFENCE
        healthy = present
        if not ap.ekf.position_ok(now_s):
            healthy &= ~mavlink.MAV_SYS_STATUS_AHRS
        if not (ap.armed or ap.prearm_ok(now_s)):
            healthy &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
        return client.mav.sys_status_encode(present, sensors, healthy, 100, 12600, 0, 100, 0, 0, 0, 0, 0, 0)

    def _skid_pwm(self) -> tuple[int, int]:
        """SERVO1 (throttle left) and SERVO3 (throttle right) of a skid-steered rover."""
        ap = self.autopilot
        throttle = ap.commanded_mps / ap.settings.max_speed_mps
        turn = ap.commanded_radps / ap.settings.max_omega_radps
        left = max(-1.0, min(1.0, throttle - turn))
        right = max(-1.0, min(1.0, throttle + turn))
        return round(PWM_NEUTRAL + PWM_SPAN * left), round(PWM_NEUTRAL + PWM_SPAN * right)

    def _nav_controller_output(self, client: Client) -> Any:
        """Where GUIDED steers: the bearing to the goal and its distance, or the heading a velocity
        target holds (distance 0); zeros outside GUIDED."""
        ap = self.autopilot
        _, _, theta = ap.pose_enu
        bearing_deg = target_deg = _ned_degrees(theta)
        distance_m = 0
        if ap.mode == Mode.GUIDED and ap.goal is not None and ap.steering is not None:
            target_deg = _ned_degrees(ap.steering.bearing_rad)
            bearing_deg = target_deg if not ap.steering.reached else bearing_deg
            distance_m = min(65535, round(ap.steering.distance_m))
        elif ap.mode == Mode.GUIDED and ap.target is not None and ap.target.heading_rad is not None:
            bearing_deg = target_deg = _ned_degrees(ap.target.heading_rad)
        speed_error = (ap.commanded_mps - ap.speed_mps) if ap.mode == Mode.GUIDED else 0.0
        return client.mav.nav_controller_output_encode(
            0.0, 0.0, bearing_deg, target_deg, distance_m, 0.0, speed_error, 0.0
        )

    def _position_target(self, client: Client, msg_id: int, boot_ms: int) -> Any | None:
        """GUIDED's target: the goal's position, or the velocity target's speed and turn rate;
        None when GUIDED has no target (Rover sends nothing then)."""
        ap = self.autopilot
        if ap.mode != Mode.GUIDED or (ap.goal is None and ap.target is None):
            return None
        mav = client.mav
        ignore_all_but_position = 0x0DF8
        if ap.goal is not None:
            north_m, east_m = ap.goal.y_m, ap.goal.x_m
            if msg_id == mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
                frame = mavlink.MAV_FRAME_LOCAL_NED
                return mav.position_target_local_ned_encode(
                    boot_ms, frame, ignore_all_but_position, north_m, east_m, 0, 0, 0, 0, 0, 0, 0, 0, 0
                )
            lat, lon = self._latlon_e7(north_m, east_m)
            frame = mavlink.MAV_FRAME_GLOBAL_INT
            return mav.position_target_global_int_encode(
                boot_ms, frame, ignore_all_but_position, lat, lon, 0, 0, 0, 0, 0, 0, 0, 0, 0
            )
        target = ap.target
        if target is None or msg_id != mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            return None
        yaw_rate = -target.omega_radps if target.omega_radps is not None else 0.0
        return mav.position_target_local_ned_encode(
            boot_ms, Frame.BODY_NED, 1511, 0, 0, 0, target.speed_mps, 0, 0, 0, 0, 0, 0, yaw_rate
        )

    def _ned(self, noisy: bool) -> tuple[float, float, float, float, float, float]:
        """(north_m, east_m, vn_mps, ve_mps, yaw_rad, yawspeed_radps) in NED from the datum."""
        ap = self.autopilot
        x_m, y_m, theta_rad = ap.pose_enu
        north_m, east_m = y_m, x_m
        if noisy:
            dn, de = self.faults.position_noise_m()
            north_m, east_m = north_m + dn, east_m + de
        yaw_rad = wrap_pi(math.pi / 2.0 - theta_rad)
        course_rad = yaw_rad - ap.slip_rad  # NED turns clockwise: a slip to the left is a smaller course
        v_mps = ap.speed_mps
        return north_m, east_m, v_mps * math.cos(course_rad), v_mps * math.sin(course_rad), yaw_rad, -ap.omega_radps

    def _latlon_e7(self, north_m: float, east_m: float) -> tuple[int, int]:
        lat_deg, lon_deg = offset_to_latlon(self.datum_deg, north_m, east_m)
        return round(lat_deg * 1e7), round(lon_deg * 1e7)


def _ned_degrees(theta_enu_rad: float) -> int:
    """An ENU angle (counter-clockwise from east) as a compass bearing, degrees 0 to 359."""
    return round(math.degrees(math.pi / 2.0 - theta_enu_rad)) % 360
