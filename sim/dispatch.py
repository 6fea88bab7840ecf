"""The SITL rover's MAVLink side: what each message asks of `RoverAutopilot`, and the telemetry
it answers with. Sockets, signing and link faults are the endpoint's (`sim.endpoint`).

`Dispatch` reads (commands, modes, velocity and position targets, fly-to commands, parameters,
rates, missions, MAVFTP, time sync, signing set-up); `Telemetry` writes (heartbeat, status,
estimator, positions, attitude, navigation, RC and servos, parameters, home as mission item 0)
from the autopilot's state, as ArduRover 4.7 does; see /work/shared/notes/mavlink-rover.md.
"""

from __future__ import annotations

import logging
import math
import zlib
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fleet.core.angles import wrap_pi
from sim import ftp
from sim.autopilot import FORCE_MAGIC, Frame, Mode, Result, RoverAutopilot, Severity
from sim.endpoint import COMPONENT_ID, Client, Endpoint
from sim.faults import Faults
from sim.geo import latlon_to_offset, offset_to_latlon
from sim.rover_params import ParamTable

log = logging.getLogger("sim.dispatch")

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
# REQUEST_DATA_STREAM (MAVProxy's way of asking for rates): stream id -> messages, grouped as
# Rover/GCS_Mavlink.cpp groups them (less what a simulated unicycle has no use for: IMU, pressure,
# vibration, AHRS2, SIMSTATE, power and memory)
DATA_STREAMS: dict[int, tuple[int, ...]] = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (
        mavlink.MAVLINK_MSG_ID_SYS_STATUS,
        mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
        mavlink.MAVLINK_MSG_ID_MISSION_CURRENT,
        mavlink.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT,
        mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT,
    ),
    mavlink.MAV_DATA_STREAM_POSITION: (
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    ),
    mavlink.MAV_DATA_STREAM_RC_CHANNELS: (mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, mavlink.MAVLINK_MSG_ID_RC_CHANNELS),
    mavlink.MAV_DATA_STREAM_EXTRA1: (mavlink.MAVLINK_MSG_ID_ATTITUDE,),
    mavlink.MAV_DATA_STREAM_EXTRA2: (mavlink.MAVLINK_MSG_ID_VFR_HUD,),
    mavlink.MAV_DATA_STREAM_EXTRA3: (
        mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
        mavlink.MAVLINK_MSG_ID_BATTERY_STATUS,
        mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
    ),
}
DATA_STREAMS[mavlink.MAV_DATA_STREAM_ALL] = tuple(m for ids in DATA_STREAMS.values() for m in ids)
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
GLOBAL_FRAMES = frozenset({0, 3, 5, 6, 10, 11})
"""MAV_FRAME_GLOBAL(_INT), _RELATIVE_ALT(_INT), _TERRAIN_ALT(_INT): latitude and longitude."""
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
        v_mps = ap.speed_mps
        return north_m, east_m, v_mps * math.cos(yaw_rad), v_mps * math.sin(yaw_rad), yaw_rad, -ap.omega_radps

    def _latlon_e7(self, north_m: float, east_m: float) -> tuple[int, int]:
        lat_deg, lon_deg = offset_to_latlon(self.datum_deg, north_m, east_m)
        return round(lat_deg * 1e7), round(lon_deg * 1e7)


def _ned_degrees(theta_enu_rad: float) -> int:
    """An ENU angle (counter-clockwise from east) as a compass bearing, degrees 0 to 359."""
    return round(math.degrees(math.pi / 2.0 - theta_enu_rad)) % 360


class Dispatch:
    """The rover's side of every conversation: each message a client sends, applied to the
    autopilot and answered; due telemetry sent on every tick. The endpoint's `Handler`."""

    def __init__(
        self,
        autopilot: RoverAutopilot,
        params: ParamTable,
        telemetry: Telemetry,
        endpoint: Endpoint,
        wall_clock: Callable[[], float],
    ) -> None:
        self.autopilot = autopilot
        self.params = params
        self.telemetry = telemetry
        self.endpoint = endpoint
        self.wall_clock = wall_clock

    # ----- the endpoint's handler ---------------------------------------------------------------
    def connected(self, client: Client, now_s: float) -> None:
        self.endpoint.send(client, self.telemetry.heartbeat(), now_s)

    def tick(self, now_s: float) -> None:
        """Physics up to now, then STATUSTEXTs and due telemetry to every client."""
        self.autopilot.advance(now_s)
        send = self.endpoint.send
        for text in self.autopilot.drain_texts():
            log.info("statustext: %s", text.text)
            for client in self.endpoint.clients:
                send(client, self.telemetry.statustext(text.severity, text.text), now_s)
        for client in list(self.endpoint.clients):
            for msg_id in client.schedule.due(now_s):
                message = self.telemetry.message(client, msg_id, now_s)
                if message is not None:
                    send(client, message, now_s)

    def received(self, client: Client, message: Any, now_s: float) -> None:
        self.autopilot.advance(now_s)  # the vehicle moves up to now before anything changes it
        if not self._for_us(message):
            return
        kind = message.get_type()
        send = self.endpoint.send
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            params = [message.param1, message.param2, message.param3, message.param4]
            frame: int | None = None
            if kind == "COMMAND_LONG":
                params += [message.param5, message.param6, message.param7]
            else:
                params += [float(message.x), float(message.y), message.z]
                frame = int(message.frame)
            mode_before = self.autopilot.mode
            replies: list[Any] = []
            if int(message.command) == mavlink.MAV_CMD_DO_REPOSITION:
                result = self._reposition(params, frame, now_s)
            else:
                result, replies = self._command(client, int(message.command), params, now_s)
            log.debug("client %s: command %d %s -> %s", client.peer, message.command, params[:3], result.name)
            ack = client.mav.command_ack_encode(
                message.command, int(result), 0, 0, message.get_srcSystem(), message.get_srcComponent()
            )
            send(client, ack, now_s)
            for reply in replies:
                send(client, reply, now_s)
            self._announce_mode(mode_before, now_s)
        elif kind == "SET_MODE":
            mode_before = self.autopilot.mode
            result = self._set_mode(int(message.base_mode), int(message.custom_mode), now_s)
            ack = client.mav.command_ack_encode(
                mavlink.MAVLINK_MSG_ID_SET_MODE, int(result), 0, 0, message.get_srcSystem(), message.get_srcComponent()
            )
            send(client, ack, now_s)
            self._announce_mode(mode_before, now_s)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self.autopilot.set_position_target(
                now_s,
                int(message.coordinate_frame),
                int(message.type_mask),
                message.vx,
                message.vy,
                message.yaw,
                message.yaw_rate,
                message.x,
                message.y,
            )
        elif kind == "SET_POSITION_TARGET_GLOBAL_INT":
            self._global_target(message, now_s)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._mission_item(client, message, now_s)
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            self._mission_request(client, message, now_s)
        elif kind == "FILE_TRANSFER_PROTOCOL":
            answer = ftp.reply(message.payload)
            if answer is not None:
                reply = client.mav.file_transfer_protocol_encode(
                    0, message.get_srcSystem(), message.get_srcComponent(), answer
                )
                send(client, reply, now_s)
        elif kind == "PARAM_REQUEST_LIST":
            for index in range(len(self.params)):
                send(client, self.telemetry.param_value(index), now_s)
        elif kind == "PARAM_REQUEST_READ":
            self._param_read(client, message, now_s)
        elif kind == "PARAM_SET":
            self._param_set(message, now_s)
        elif kind == "MISSION_REQUEST_LIST":
            items = 1 if message.mission_type == mavlink.MAV_MISSION_TYPE_MISSION else 0  # home is item 0
            count = client.mav.mission_count_encode(
                message.get_srcSystem(), message.get_srcComponent(), items, message.mission_type
            )
            send(client, count, now_s)
        elif kind in ("MISSION_COUNT", "MISSION_CLEAR_ALL"):
            empty = kind == "MISSION_CLEAR_ALL" or message.count == 0
            result = mavlink.MAV_MISSION_ACCEPTED if empty else mavlink.MAV_MISSION_UNSUPPORTED
            ack = client.mav.mission_ack_encode(
                message.get_srcSystem(), message.get_srcComponent(), result, message.mission_type
            )
            send(client, ack, now_s)
        elif kind == "REQUEST_DATA_STREAM":
            for msg_id in DATA_STREAMS.get(int(message.req_stream_id), ()):
                rate = float(message.req_message_rate) if message.start_stop else 0.0
                client.schedule.set_rate_hz(msg_id, rate, now_s)
        elif kind == "TIMESYNC":
            if message.tc1 == 0:
                now_ns = int(self.wall_clock() * 1e9)
                send(client, client.mav.timesync_encode(now_ns, message.ts1), now_s)
        elif kind == "SETUP_SIGNING":
            self._setup_signing(message)

    # ----- what arrives -------------------------------------------------------------------------
    def _for_us(self, message: Any) -> bool:
        """Broadcast, or addressed to this autopilot (another component, a camera say, is not us)."""
        system = getattr(message, "target_system", 0)
        component = getattr(message, "target_component", 0)
        return system in (0, self.endpoint.system_id) and component in (0, COMPONENT_ID)

    def _command(self, client: Client, command: int, p: list[float], now_s: float) -> tuple[Result, list[Any]]:
        """A COMMAND_LONG / COMMAND_INT: its result and what to send after the ACK."""
        ap = self.autopilot
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = round(p[1]) == FORCE_MAGIC
            if p[0] == 1.0:
                return ap.arm(now_s, force), []
            if p[0] == 0.0:
                return ap.disarm(now_s, force), []
            return Result.UNSUPPORTED, []
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            return self._set_mode(int(p[0]), int(p[1]), now_s), []
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(p[0]), p[1]
            if not client.schedule.set_interval(msg_id, interval_us, now_s):
                return Result.DENIED, []
            return Result.ACCEPTED, []
        if command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = int(p[0])
            if not client.schedule.knows(msg_id):
                return Result.DENIED, []
            interval = client.schedule.interval_s(msg_id)
            interval_us = -1 if interval is None else round(interval * 1e6)
            return Result.ACCEPTED, [client.mav.message_interval_encode(msg_id, interval_us)]
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0])
            if msg_id == mavlink.MAVLINK_MSG_ID_PARAM_VALUE:
                found = self.params.at(int(p[1])) is not None
                return (Result.ACCEPTED, [self.telemetry.param_value(int(p[1]))]) if found else (Result.DENIED, [])
            reply = self.telemetry.message(client, msg_id, now_s)
            return (Result.ACCEPTED, [reply]) if reply is not None else (Result.DENIED, [])
        if command == mavlink.MAV_CMD_GET_HOME_POSITION:
            return Result.ACCEPTED, [self.telemetry.home_position(client)]
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return Result.ACCEPTED, [self.telemetry.autopilot_version(client)]
        return Result.UNSUPPORTED, []

    def _announce_mode(self, before: Mode, now_s: float) -> None:
        """A HEARTBEAT to every client at once when the mode changed, as ArduPilot sends one."""
        if self.autopilot.mode != before:
            for other in self.endpoint.clients:
                self.endpoint.send(other, self.telemetry.heartbeat(), now_s)

    def _fly_to(self, lat_deg: float, lon_deg: float, speed_mps: float | None, now_s: float) -> bool:
        north_m, east_m = latlon_to_offset(self.telemetry.datum_deg, lat_deg, lon_deg)
        return self.autopilot.set_goal(now_s, east_m, north_m, speed_mps)

    def _reposition(self, p: list[float], frame: int | None, now_s: float) -> Result:
        """MAV_CMD_DO_REPOSITION as Rover takes it: denied outside GUIDED unless param2 asks for
        the mode change, denied for a frame or a latitude/longitude it cannot use; param1 > 0 is a
        speed. COMMAND_INT carries 1e7 degrees, COMMAND_LONG degrees."""
        if frame is not None and frame not in GLOBAL_FRAMES:
            return Result.DENIED
        lat_deg, lon_deg = (p[4] / 1e7, p[5] / 1e7) if frame is not None else (p[4], p[5])
        if not (math.isfinite(lat_deg) and math.isfinite(lon_deg) and abs(lat_deg) <= 90 and abs(lon_deg) <= 180):
            return Result.DENIED
        change_mode = int(p[1]) & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE if math.isfinite(p[1]) else 0
        if self.autopilot.mode != Mode.GUIDED:
            if not change_mode:
                return Result.DENIED
            if self.autopilot.set_mode(Mode.GUIDED, now_s) != Result.ACCEPTED:
                return Result.FAILED
        speed = p[0] if math.isfinite(p[0]) and p[0] > 0.0 else None
        return Result.ACCEPTED if self._fly_to(lat_deg, lon_deg, speed, now_s) else Result.FAILED

    def _global_target(self, message: Any, now_s: float) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT: a latitude/longitude (or NED velocities) in GUIDED,
        handled as the local target at that point from the origin."""
        if int(message.coordinate_frame) not in GLOBAL_FRAMES:
            return
        north_m, east_m = latlon_to_offset(self.telemetry.datum_deg, message.lat_int / 1e7, message.lon_int / 1e7)
        self.autopilot.set_position_target(
            now_s,
            Frame.LOCAL_NED,
            int(message.type_mask),
            message.vx,
            message.vy,
            message.yaw,
            message.yaw_rate,
            north_m,
            east_m,
        )

    def _mission_item(self, client: Client, message: Any, now_s: float) -> None:
        """current = 2 is a guided fly-to (MISSION_ACK ACCEPTED, or ERROR outside GUIDED, as
        Rover's handle_guided_request); anything else would be a mission upload, which this rover
        does not take."""
        result = mavlink.MAV_MISSION_UNSUPPORTED
        if int(message.current) == 2 and int(message.command) == mavlink.MAV_CMD_NAV_WAYPOINT:
            scale = 1e7 if message.get_type() == "MISSION_ITEM_INT" else 1.0
            lat_deg, lon_deg = message.x / scale, message.y / scale
            accepted = int(message.frame) in GLOBAL_FRAMES and self._fly_to(lat_deg, lon_deg, None, now_s)
            result = mavlink.MAV_MISSION_ACCEPTED if accepted else mavlink.MAV_MISSION_ERROR
        ack = client.mav.mission_ack_encode(
            message.get_srcSystem(), message.get_srcComponent(), result, message.mission_type
        )
        self.endpoint.send(client, ack, now_s)

    def _mission_request(self, client: Client, message: Any, now_s: float) -> None:
        """Item 0 of the mission is home; there is no other."""
        if message.seq == 0 and message.mission_type == mavlink.MAV_MISSION_TYPE_MISSION:
            to = (message.get_srcSystem(), message.get_srcComponent())
            reply = self.telemetry.home_item(client, to, as_int=message.get_type() == "MISSION_REQUEST_INT")
        else:
            reply = client.mav.mission_ack_encode(
                message.get_srcSystem(),
                message.get_srcComponent(),
                mavlink.MAV_MISSION_INVALID_SEQUENCE,
                message.mission_type,
            )
        self.endpoint.send(client, reply, now_s)

    def _set_mode(self, base_mode: int, custom_mode: int, now_s: float) -> Result:
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Result.DENIED  # Rover takes custom modes only
        return self.autopilot.set_mode(custom_mode, now_s)

    def _param_read(self, client: Client, message: Any, now_s: float) -> None:
        if message.param_index >= 0:
            index = int(message.param_index)
            if self.params.at(index) is None:
                return
        else:
            found = self.params.find(_param_name(message.param_id))
            if found is None:
                return  # Rover stays silent about names it does not have
            index = found[0]
        self.endpoint.send(client, self.telemetry.param_value(index), now_s)

    def _param_set(self, message: Any, now_s: float) -> None:
        name = _param_name(message.param_id)
        changed = self.params.set(name, float(message.param_value))
        if changed is None:
            return
        index, param = changed
        if name == "WP_SPEED":
            self.autopilot.set_limits(max_speed_mps=param.value)
        elif name == "ATC_STR_RAT_MAX":
            self.autopilot.set_limits(max_omega_radps=math.radians(param.value))
        elif name == "WP_RADIUS":
            self.autopilot.set_wp_radius(param.value)
        for other in self.endpoint.clients:  # every ground station learns of the change
            self.endpoint.send(other, self.telemetry.param_value(index), now_s)

    def _setup_signing(self, message: Any) -> None:
        """SETUP_SIGNING: ignored while armed; an all-zero key turns signing off on every client."""
        if self.autopilot.armed:
            log.warning("SETUP_SIGNING refused while armed")
            return
        key = bytes(message.secret_key)
        self.endpoint.set_signing_key(key if any(key) else None, int(message.initial_timestamp))


def _param_name(raw: Any) -> str:
    text = raw.decode(errors="replace") if isinstance(raw, bytes | bytearray) else str(raw)
    return text.split("\0", 1)[0]
