"""The SITL rover's MAVLink 2 endpoint: one rover on TCP 127.0.0.1:(base_port + 10 × number).

A single-threaded selector loop serves any number of clients at once (a bridge and a ground
station), each with its own pymavlink encoder/decoder, its own telemetry rates and its own
delay line, all sharing one `RoverAutopilot`. pymavlink stays in this module; the autopilot,
the rates, the faults and the parameters are pure modules beside it.
"""

from __future__ import annotations

import logging
import math
import selectors
import socket
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from bridges.mavlink.signing import SigningKeyError, fleet_key
from fleet.config import SIGNING_KEY_ENV, ConfigError, FleetConfig
from fleet.core.angles import wrap_pi
from fleet.core.hierarchy import Label
from sim.autopilot import FORCE_MAGIC, Mode, Result, RoverAutopilot, RoverSettings, Severity
from sim.faults import DelayLine, Faults, FaultSettings
from sim.geo import offset_to_latlon
from sim.rover_params import ParamTable, rover_params
from sim.streams import MessageSchedule

log = logging.getLogger("sim.sitl")

HOST = "127.0.0.1"
ALTITUDE_AMSL_M = 584.0
"""ArduPilot SITL's default home altitude."""
COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1
FLIGHT_SW_VERSION = (4 << 24) | (7 << 16) | (0 << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01, the origin of MAVLink 2 signing timestamps
MAX_BACKLOG_BYTES = 1 << 20
"""A client that lets this much pile up unread is dropped rather than allowed to stall the rover."""
MAX_WAIT_S = 0.05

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
}
# REQUEST_DATA_STREAM (MAVProxy's way of asking for rates): stream id -> messages
DATA_STREAMS: dict[int, tuple[int, ...]] = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT),
    mavlink.MAV_DATA_STREAM_POSITION: (
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    ),
    mavlink.MAV_DATA_STREAM_EXTRA1: (mavlink.MAVLINK_MSG_ID_ATTITUDE,),
    mavlink.MAV_DATA_STREAM_EXTRA2: (mavlink.MAVLINK_MSG_ID_VFR_HUD,),
    mavlink.MAV_DATA_STREAM_EXTRA3: (mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, mavlink.MAVLINK_MSG_ID_BATTERY_STATUS),
}
DATA_STREAMS[mavlink.MAV_DATA_STREAM_ALL] = tuple(m for ids in DATA_STREAMS.values() for m in ids)


@dataclass(frozen=True)
class SitlSpec:
    """Everything one rover takes from the fleet config."""

    label: Label
    number: int
    port: int
    system_id: int
    start_pose_enu: tuple[float, float, float]
    datum_deg: tuple[float, float]
    settings: RoverSettings
    faults: FaultSettings
    seed: int
    signing_key: bytes | None

    @classmethod
    def from_config(cls, config: FleetConfig, label: Label) -> SitlSpec:
        robot = next((r for r in config.formation().hierarchy.robots if r.label == label), None)
        if robot is None:
            raise ConfigError(f"no robot {label} in fleet {config.fleet.name}")
        override = config.bridge.robots.get(label.key())
        system_id = override.system_id if override is not None and override.system_id else config.bridge.system_id
        sitl = config.sitl
        settings = RoverSettings(
            max_speed_mps=config.robot.max_speed_mps,
            max_omega_radps=config.robot.max_omega_radps,
            max_accel_mps2=sitl.max_accel_mps2,
            time_constant_s=sitl.time_constant_s,
            physics_hz=sitl.physics_hz,
            prearm_delay_s=sitl.prearm_delay_s,
        )
        faults = FaultSettings(sitl.position_noise_m, sitl.latency_s, sitl.packet_loss)
        key = signing_key(config) if sitl.require_signing else None
        if sitl.require_signing and key is None:
            raise ConfigError(f"sitl.require_signing: needs bridge.signing_key or ${SIGNING_KEY_ENV} (64 hex digits)")
        return cls(
            label,
            robot.number,
            config.bridge.port_for(robot.number),
            system_id,
            config.start_pose(robot.number),
            config.fleet.datum,
            settings,
            faults,
            sitl.seed,
            key,
        )


def signing_key(config: FleetConfig) -> bytes | None:
    """The fleet's 32-byte MAVLink signing key, found as the bridge finds it."""
    try:
        return fleet_key(config)
    except SigningKeyError as error:
        raise ConfigError(str(error)) from None


def signing_timestamp(unix_s: float) -> int:
    """MAVLink 2 signing time: 10 µs units since 2015-01-01."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * 100_000))


class _Outbox:
    """The file pymavlink writes encoded messages to; the link takes them one by one."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.frames.append(bytes(data))


class Link:
    """One client connection: decoder, encoder, rates, delay line and unsent bytes."""

    def __init__(
        self, sock: socket.socket, peer: str, link_id: int, system_id: int, now_s: float, latency_s: float
    ) -> None:
        self.sock = sock
        self.peer = peer
        self.link_id = link_id
        self.outbox = _Outbox()
        self.mav = mavlink.MAVLink(self.outbox, srcSystem=system_id, srcComponent=COMPONENT_ID)
        self.mav.robust_parsing = True
        self.schedule = MessageSchedule(DEFAULT_RATES_S, now_s)
        self.delay: DelayLine[bytes] = DelayLine(latency_s)
        self.pending = bytearray()
        self.rejected = 0
        self.closed = False


class SitlRover:
    """One simulated ArduPilot Rover behind a TCP port. `serve(stop)` runs until `stop` is set."""

    def __init__(
        self, spec: SitlSpec, clock: Callable[[], float] = time.monotonic, wall_clock: Callable[[], float] = time.time
    ) -> None:
        self.spec = spec
        self.clock = clock
        self.wall_clock = wall_clock
        now = clock()
        self.autopilot = RoverAutopilot(spec.start_pose_enu, spec.settings, now)
        self.faults = Faults(spec.faults, spec.seed, spec.number)
        self.params: ParamTable = rover_params(
            spec.system_id, spec.settings.max_speed_mps, spec.settings.max_omega_radps, spec.settings.max_accel_mps2
        )
        self.signing_key = spec.signing_key
        self.links: list[Link] = []
        self._next_link_id = 0
        self._selector = selectors.DefaultSelector()
        self._server: socket.socket | None = None

    # ----- the loop -----------------------------------------------------------------------------
    def bind(self) -> None:
        server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            server.bind((HOST, self.spec.port))
        except OSError as error:
            server.close()
            raise OSError(
                f"rover {self.spec.label}: cannot listen on {HOST}:{self.spec.port}: {error.strerror}"
            ) from None
        server.listen(8)
        server.setblocking(False)
        self._server = server
        self._selector.register(server, selectors.EVENT_READ, None)

    def serve(self, stop: threading.Event) -> None:
        if self._server is None:
            self.bind()
        try:
            while not stop.is_set():
                now = self.clock()
                wait_s = min(MAX_WAIT_S, max(0.0, self._next_wake_s() - now))
                for key, events in self._selector.select(wait_s):
                    if key.data is None:
                        self._accept()
                        continue
                    link: Link = key.data
                    if events & selectors.EVENT_READ:
                        self._read(link)
                    if events & selectors.EVENT_WRITE and not link.closed:
                        self._write(link)
                self.tick(self.clock())
        finally:
            self.close()

    def tick(self, now_s: float) -> None:
        """Physics up to now, then STATUSTEXTs and due telemetry to every link."""
        self.autopilot.advance(now_s)
        for text in self.autopilot.drain_texts():
            log.info("statustext: %s", text.text)
            for link in self.links:
                self._send(link, self._statustext(text.severity, text.text), now_s)
        for link in list(self.links):
            for msg_id in link.schedule.due(now_s):
                message = self._telemetry(link, msg_id, now_s)
                if message is not None:
                    self._send(link, message, now_s)
            self._release(link, now_s)

    def close(self) -> None:
        for link in list(self.links):
            self._drop(link, "rover stopping")
        if self._server is not None:
            self._selector.unregister(self._server)
            self._server.close()
            self._server = None
        self._selector.close()

    def _next_wake_s(self) -> float:
        times = [self.clock() + MAX_WAIT_S]
        for link in self.links:
            for t in (link.schedule.next_due_s(), link.delay.next_release_s()):
                if t is not None:
                    times.append(t)
        return min(times)

    # ----- sockets ------------------------------------------------------------------------------
    def _accept(self) -> None:
        if self._server is None:
            return
        try:
            sock, address = self._server.accept()
        except BlockingIOError:
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        link = Link(
            sock,
            f"{address[0]}:{address[1]}",
            self._next_link_id,
            self.spec.system_id,
            self.clock(),
            self.spec.faults.latency_s,
        )
        self._next_link_id = (self._next_link_id + 1) % 256
        self._apply_signing(link)
        self.links.append(link)
        self._selector.register(sock, selectors.EVENT_READ, link)
        log.info("client %s connected (%d linked)", link.peer, len(self.links))
        self._send(link, self._heartbeat(), self.clock())

    def _read(self, link: Link) -> None:
        try:
            data = link.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as error:
            self._drop(link, str(error))
            return
        if not data:
            self._drop(link, "disconnected")
            return
        now = self.clock()
        self.autopilot.advance(now)
        try:
            messages = link.mav.parse_buffer(data) or []
        except mavlink.MAVError as error:  # robust parsing reports most problems as bad data instead
            log.debug("client %s: undecodable bytes: %s", link.peer, error)
            return
        for message in messages:
            if message.get_type() == "BAD_DATA":
                if "signature" in str(getattr(message, "reason", "")).lower():
                    link.rejected += 1
                    log.debug("client %s: refused a message without a valid signature", link.peer)
                continue
            if self.faults.lose_incoming():
                continue
            self._handle(link, message, now)

    def _send(self, link: Link, message: Any, now_s: float) -> None:
        if link.closed:
            return
        if link.mav.signing.sign_outgoing:
            link.mav.signing.timestamp = max(link.mav.signing.timestamp, signing_timestamp(self.wall_clock()))
        link.mav.send(message)
        for frame in link.outbox.frames:
            if not self.faults.lose_outgoing():
                link.delay.put(frame, now_s)
        link.outbox.frames.clear()
        if link.delay.latency_s == 0.0:
            self._release(link, now_s)

    def _release(self, link: Link, now_s: float) -> None:
        for frame in link.delay.ready(now_s):
            link.pending += frame
        if link.pending:
            self._write(link)

    def _write(self, link: Link) -> None:
        if link.closed:
            return
        try:
            sent = link.sock.send(link.pending)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError as error:
            self._drop(link, str(error))
            return
        del link.pending[:sent]
        if len(link.pending) > MAX_BACKLOG_BYTES:
            self._drop(link, "not reading its telemetry")
            return
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if link.pending else 0)
        self._selector.modify(link.sock, events, link)

    def _drop(self, link: Link, why: str) -> None:
        if link.closed:
            return
        link.closed = True
        try:
            self._selector.unregister(link.sock)
        except (KeyError, ValueError):
            pass
        link.sock.close()
        self.links.remove(link)
        log.info("client %s gone (%s); %d linked", link.peer, why, len(self.links))

    # ----- signing ------------------------------------------------------------------------------
    def _apply_signing(self, link: Link) -> None:
        signing = link.mav.signing
        if self.signing_key is None:
            signing.secret_key = None
            signing.sign_outgoing = False
            signing.allow_unsigned_callback = None
            return
        signing.secret_key = self.signing_key
        signing.sign_outgoing = True
        signing.link_id = link.link_id
        signing.timestamp = max(signing.timestamp, signing_timestamp(self.wall_clock()))
        # like ArduPilot, only RADIO_STATUS (from a radio, which cannot sign) passes unsigned
        signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id == mavlink.MAVLINK_MSG_ID_RADIO_STATUS

    def _setup_signing(self, message: Any) -> None:
        """SETUP_SIGNING: ignored while armed; an all-zero key turns signing off on every link."""
        if self.autopilot.armed:
            log.warning("SETUP_SIGNING refused while armed")
            return
        key = bytes(message.secret_key)
        self.signing_key = None if not any(key) else key
        for link in self.links:
            if self.signing_key is not None:
                link.mav.signing.timestamp = max(link.mav.signing.timestamp, int(message.initial_timestamp))
            self._apply_signing(link)
        log.info("signing %s", "off" if self.signing_key is None else "on with a new key")

    # ----- what arrives -------------------------------------------------------------------------
    def _for_us(self, message: Any) -> bool:
        """Broadcast, or addressed to this autopilot (another component, a camera say, is not us)."""
        system = getattr(message, "target_system", 0)
        component = getattr(message, "target_component", 0)
        return system in (0, self.spec.system_id) and component in (0, COMPONENT_ID)

    def _handle(self, link: Link, message: Any, now_s: float) -> None:
        kind = message.get_type()
        if not self._for_us(message):
            return
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            params = [message.param1, message.param2, message.param3, message.param4]
            if kind == "COMMAND_LONG":
                params += [message.param5, message.param6, message.param7]
            else:
                params += [float(message.x), float(message.y), message.z]
            result, replies = self._command(link, int(message.command), params, now_s)
            log.debug("client %s: command %d %s -> %s", link.peer, message.command, params[:3], result.name)
            ack = link.mav.command_ack_encode(
                message.command, int(result), 0, 0, message.get_srcSystem(), message.get_srcComponent()
            )
            self._send(link, ack, now_s)
            for reply in replies:
                self._send(link, reply, now_s)
        elif kind == "SET_MODE":
            result = self._set_mode(int(message.base_mode), int(message.custom_mode), now_s)
            ack = link.mav.command_ack_encode(
                mavlink.MAVLINK_MSG_ID_SET_MODE, int(result), 0, 0, message.get_srcSystem(), message.get_srcComponent()
            )
            self._send(link, ack, now_s)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self.autopilot.set_position_target(
                now_s,
                int(message.coordinate_frame),
                int(message.type_mask),
                message.vx,
                message.vy,
                message.yaw,
                message.yaw_rate,
            )
        elif kind == "PARAM_REQUEST_LIST":
            for index in range(len(self.params)):
                self._send(link, self._param_value(index), now_s)
        elif kind == "PARAM_REQUEST_READ":
            self._param_read(link, message, now_s)
        elif kind == "PARAM_SET":
            self._param_set(message, now_s)
        elif kind == "MISSION_REQUEST_LIST":
            self._send(
                link,
                link.mav.mission_count_encode(
                    message.get_srcSystem(), message.get_srcComponent(), 0, message.mission_type
                ),
                now_s,
            )
        elif kind in ("MISSION_COUNT", "MISSION_CLEAR_ALL"):
            empty = kind == "MISSION_CLEAR_ALL" or message.count == 0
            result = mavlink.MAV_MISSION_ACCEPTED if empty else mavlink.MAV_MISSION_UNSUPPORTED
            self._send(
                link,
                link.mav.mission_ack_encode(
                    message.get_srcSystem(), message.get_srcComponent(), result, message.mission_type
                ),
                now_s,
            )
        elif kind == "REQUEST_DATA_STREAM":
            for msg_id in DATA_STREAMS.get(int(message.req_stream_id), ()):
                rate = float(message.req_message_rate) if message.start_stop else 0.0
                link.schedule.set_rate_hz(msg_id, rate, now_s)
        elif kind == "TIMESYNC":
            if message.tc1 == 0:
                now_ns = int(self.wall_clock() * 1e9)
                self._send(link, link.mav.timesync_encode(now_ns, message.ts1), now_s)
        elif kind == "SETUP_SIGNING":
            self._setup_signing(message)

    def _command(self, link: Link, command: int, p: list[float], now_s: float) -> tuple[Result, list[Any]]:
        """A COMMAND_LONG / COMMAND_INT: its result and what to send after the ACK."""
        ap = self.autopilot
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = int(round(p[1])) == FORCE_MAGIC
            if p[0] == 1.0:
                return ap.arm(now_s, force), []
            if p[0] == 0.0:
                return ap.disarm(now_s, force), []
            return Result.UNSUPPORTED, []
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            return self._set_mode(int(p[0]), int(p[1]), now_s), []
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(p[0]), p[1]
            if not link.schedule.set_interval(msg_id, interval_us, now_s):
                return Result.DENIED, []
            return Result.ACCEPTED, []
        if command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = int(p[0])
            if not link.schedule.knows(msg_id):
                return Result.DENIED, []
            interval = link.schedule.interval_s(msg_id)
            interval_us = -1 if interval is None else int(round(interval * 1e6))
            return Result.ACCEPTED, [link.mav.message_interval_encode(msg_id, interval_us)]
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0])
            if msg_id == mavlink.MAVLINK_MSG_ID_PARAM_VALUE:
                param = self._param_value(int(p[1])) if self.params.at(int(p[1])) is not None else None
                return (Result.ACCEPTED, [param]) if param is not None else (Result.DENIED, [])
            reply = self._telemetry(link, msg_id, now_s)
            return (Result.ACCEPTED, [reply]) if reply is not None else (Result.DENIED, [])
        if command == mavlink.MAV_CMD_GET_HOME_POSITION:
            return Result.ACCEPTED, [self._home_position(link)]
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return Result.ACCEPTED, [self._autopilot_version(link)]
        return Result.UNSUPPORTED, []

    def _set_mode(self, base_mode: int, custom_mode: int, now_s: float) -> Result:
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Result.DENIED  # Rover takes custom modes only
        return self.autopilot.set_mode(custom_mode, now_s)

    def _param_read(self, link: Link, message: Any, now_s: float) -> None:
        if message.param_index >= 0:
            index = int(message.param_index)
            if self.params.at(index) is None:
                return
        else:
            found = self.params.find(_param_name(message.param_id))
            if found is None:
                return  # Rover stays silent about names it does not have
            index = found[0]
        self._send(link, self._param_value(index), now_s)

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
        for other in self.links:  # every ground station learns of the change
            self._send(other, self._param_value(index), now_s)

    # ----- what leaves --------------------------------------------------------------------------
    def _heartbeat(self) -> Any:
        ap = self.autopilot
        base_mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if ap.mode != Mode.MANUAL:
            base_mode |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if ap.mode == Mode.GUIDED:
            base_mode |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if ap.armed:
            base_mode |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        state = mavlink.MAV_STATE_ACTIVE if ap.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base_mode, int(ap.mode), state, 3
        )

    def _statustext(self, severity: Severity, text: str) -> Any:
        return mavlink.MAVLink_statustext_message(int(severity), text.encode()[:50], 0, 0)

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
        lat_deg, lon_deg = offset_to_latlon(self.spec.datum_deg, north_m, east_m)
        return int(round(lat_deg * 1e7)), int(round(lon_deg * 1e7))

    def _home_position(self, link: Link) -> Any:
        lat, lon = self._latlon_e7(0.0, 0.0)
        return link.mav.home_position_encode(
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

    def _autopilot_version(self, link: Link) -> Any:
        uid = zlib.crc32(f"{self.spec.label}:{self.spec.port}".encode())
        return link.mav.autopilot_version_encode(
            CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, list(b"fleetsim"), [0] * 8, [0] * 8, 0, 0, uid
        )

    def _param_value(self, index: int) -> Any:
        param = self.params.at(index)
        if param is None:
            raise IndexError(f"no parameter {index}")
        return mavlink.MAVLink_param_value_message(
            param.name.encode(), param.value, param.type, len(self.params), index
        )

    def _telemetry(self, link: Link, msg_id: int, now_s: float) -> Any | None:
        """The message `msg_id` as of now, or None for one this rover does not send."""
        ap = self.autopilot
        boot_ms = ap.time_boot_ms(now_s)
        mav = link.mav
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return self._heartbeat()
        if msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = (
                mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
                | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
                | mavlink.MAV_SYS_STATUS_SENSOR_GPS
                | mavlink.MAV_SYS_STATUS_AHRS
                | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
            )
            healthy = sensors if ap.prearm_ok(now_s) else sensors & ~mavlink.MAV_SYS_STATUS_AHRS
            return mav.sys_status_encode(sensors, sensors, healthy, 100, 12600, 0, 100, 0, 0, 0, 0, 0, 0)
        if msg_id == mavlink.MAVLINK_MSG_ID_SYSTEM_TIME:
            return mav.system_time_encode(int(self.wall_clock() * 1e6), boot_ms)
        if msg_id == mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            lat, lon = self._latlon_e7(0.0, 0.0)
            return mav.gps_global_origin_encode(lat, lon, int(ALTITUDE_AMSL_M * 1000), int(self.wall_clock() * 1e6))
        if msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            return self._home_position(link)
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._autopilot_version(link)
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
        heading_cdeg = int(round(math.degrees(yaw_rad) * 100.0)) % 36000
        if msg_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return mav.local_position_ned_encode(boot_ms, north_m, east_m, 0.0, vn_mps, ve_mps, 0.0)
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            return mav.attitude_encode(boot_ms, 0.0, 0.0, yaw_rad, 0.0, 0.0, yawspeed)
        if msg_id in (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT):
            lat, lon = self._latlon_e7(north_m, east_m)
            alt_mm = int(ALTITUDE_AMSL_M * 1000)
            if msg_id == mavlink.MAVLINK_MSG_ID_GPS_RAW_INT:
                speed_cms = int(round(abs(ap.speed_mps) * 100))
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
                boot_ms, lat, lon, alt_mm, 0, int(round(vn_mps * 100)), int(round(ve_mps * 100)), 0, heading_cdeg
            )
        if msg_id == mavlink.MAVLINK_MSG_ID_VFR_HUD:
            throttle = int(min(100, abs(ap.commanded_mps) / self.autopilot.settings.max_speed_mps * 100))
            return mav.vfr_hud_encode(0.0, abs(ap.speed_mps), heading_cdeg // 100, throttle, ALTITUDE_AMSL_M, 0.0)
        return None


def _param_name(raw: Any) -> str:
    text = raw.decode(errors="replace") if isinstance(raw, bytes | bytearray) else str(raw)
    return text.split("\0", 1)[0]


def run_rover(config: FleetConfig, label: Label, stop: threading.Event) -> None:
    """`fleet sitl CONFIG --robot L/I/J`: one rover in the foreground until `stop` is set."""
    spec = SitlSpec.from_config(config, label)
    rover = SitlRover(spec)
    rover.bind()
    x_m, y_m, theta_rad = spec.start_pose_enu
    log.info(
        "rover %s (number %d, system %d) listening on tcp:%s:%d; starts at x=%.2f y=%.2f m, theta=%.3f rad%s",
        label,
        spec.number,
        spec.system_id,
        HOST,
        spec.port,
        x_m,
        y_m,
        theta_rad,
        ", signing required" if spec.signing_key is not None else "",
    )
    rover.serve(stop)
    log.info("rover %s stopped", label)
