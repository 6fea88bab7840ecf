"""One MAVLink link to one vehicle: the only module that imports pymavlink.

It opens a pymavlink connection with a bounded wait, reads whatever has arrived, and writes the
handful of messages a ground control station needs. Writes come from several threads (the
agent's control loop, the heartbeat, the link's own reader), so they share a lock: pymavlink's
sequence numbers and signing timestamps are not thread-safe. The socket is non-blocking, so a
write never waits for a stalled vehicle; a full send buffer drops the message.

Urls are pymavlink's connection strings (`tcp:HOST:PORT`, `udpin:0.0.0.0:14550`,
`udpout:HOST:PORT` as mavlink-router and MAVProxy forward, a device `/dev/ttyUSB0,57600`), and
`serial:DEVICE[:BAUD]` for a serial device at a baud rate (pymavlink's default 115200 without).
"""

from __future__ import annotations

import os
import socket
import threading
import time
from typing import Any

# Speak MAVLink 2 from the first byte (signing needs it); pymavlink reads this at dialect load.
os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil

from fleet.contract import tcp

mavutil.set_dialect("ardupilotmega")
mavlink: Any = mavutil.mavlink

MAV_TYPE_GCS = mavlink.MAV_TYPE_GCS
MAV_TYPE_GROUND_ROVER = mavlink.MAV_TYPE_GROUND_ROVER
MAV_AUTOPILOT_INVALID = mavlink.MAV_AUTOPILOT_INVALID
MAV_MODE_FLAG_SAFETY_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
MAV_RESULT_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
MAV_RESULT_IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS
MAV_CMD_DO_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
MAV_CMD_COMPONENT_ARM_DISARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
MAV_CMD_SET_MESSAGE_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
MAV_CMD_REQUEST_MESSAGE = mavlink.MAV_CMD_REQUEST_MESSAGE
MSG_LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
MSG_ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
MSG_GLOBAL_POSITION_INT = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
MSG_GPS_GLOBAL_ORIGIN = mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN

# Body-frame velocity and yaw rate only: ignore position, vz, acceleration and yaw (0x05E7).
# ArduPilot Rover drops the velocity if the vy bit is set, and the whole message if every
# acceleration bit is clear (see the notes on ArduPilot Rover GUIDED).
VELOCITY_YAW_RATE_MASK = 1511
MAV_FRAME_BODY_NED = mavlink.MAV_FRAME_BODY_NED

GCS_COMPONENT = mavlink.MAV_COMP_ID_MISSIONPLANNER


def result_name(result: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name.removeprefix("MAV_RESULT_") if entry is not None else str(result)


class LinkError(OSError):
    """The link cannot be opened."""


class _BoundedTcp(mavutil.mavtcp):  # type: ignore[misc]
    """pymavlink's TCP client with a connect timeout, and silent on EOF: we notice a dead peer by
    its silence and reopen the link ourselves."""

    def __init__(self, address: str, timeout_s: float, **kwargs: Any) -> None:
        self._connect_timeout_s = timeout_s
        self.peer_closed = False
        super().__init__(address, autoreconnect=False, retries=0, **kwargs)

    def do_connect(self) -> None:
        self.port = tcp.connect(self.destination_addr, self._connect_timeout_s)
        self.port.setblocking(False)
        self.port.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        mavutil.set_close_on_exec(self.port.fileno())

    def handle_disconnect(self) -> None:
        self.peer_closed = True

    def handle_eof(self) -> None:
        self.peer_closed = True


DEFAULT_BAUD = 115200


def parse_serial_url(url: str) -> tuple[str, int]:
    """`serial:DEVICE[:BAUD]` as (device, baud); ValueError naming the url if the baud is not a rate."""
    device, _, baud_text = url.removeprefix("serial:").partition(":")
    if not device:
        raise ValueError(f"{url}: no device (serial:/dev/ttyUSB0:57600)")
    try:
        baud = int(baud_text) if baud_text else DEFAULT_BAUD
    except ValueError:
        raise ValueError(f"{url}: baud rate {baud_text!r} is not a number") from None
    if not 50 <= baud <= 10_000_000:
        raise ValueError(f"{url}: baud rate {baud} out of range")
    return device, baud


def _open_serial(url: str, source_system: int) -> Any:
    """A serial link whose writes never block: a full output buffer drops the message, as on a socket."""
    device, baud = parse_serial_url(url)
    try:
        connection = mavutil.mavserial(device, baud=baud, source_system=source_system, source_component=GCS_COMPONENT)
    except Exception as error:  # pyserial's SerialException is an OSError only on some versions
        raise OSError(str(error)) from None
    connection.port.write_timeout = 0
    return connection


class Link:
    """An open MAVLink connection, as a GCS (system 255) would hold it."""

    def __init__(self, connection: Any, url: str, signing_key: bytes | None) -> None:
        self._conn = connection
        self.url = url
        self._write_lock = threading.Lock()
        self.unsigned_received = 0
        self.signed = signing_key is not None
        if signing_key is not None:
            connection.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=self._count_unsigned)

    def _count_unsigned(self, _mav: Any, _msg_id: int) -> bool:
        """Signing protects the vehicle from commands it did not ask for: we sign every command.
        A vehicle that does not sign its own telemetry (signing not enabled on its side) is still
        heard, and counted, so health can say so; a badly signed message is still dropped."""
        self.unsigned_received += 1
        return True

    @classmethod
    def open(cls, url: str, timeout_s: float, signing_key: bytes | None = None, source_system: int = 255) -> Link:
        """Connect within `timeout_s` (retrying while refused), or raise LinkError naming the url."""
        deadline = time.monotonic() + timeout_s
        last_error: Exception | None = None
        while True:
            remaining = deadline - time.monotonic()
            try:
                if url.startswith("serial:"):
                    connection = _open_serial(url, source_system)
                elif url.startswith("tcp:"):
                    connection = _BoundedTcp(
                        url[4:],
                        max(0.1, min(remaining, 5.0)),
                        source_system=source_system,
                        source_component=GCS_COMPONENT,
                    )
                else:
                    connection = mavutil.mavlink_connection(
                        url, source_system=source_system, source_component=GCS_COMPONENT, retries=0
                    )
                return cls(connection, url, signing_key)
            except (OSError, ValueError) as error:
                last_error = error
            if time.monotonic() + 0.25 > deadline:
                why = f"{type(last_error).__name__}: {last_error}" if last_error else "timed out"
                raise LinkError(f"cannot connect to {url} within {timeout_s:g} s ({why})")
            time.sleep(0.25)

    @property
    def peer_closed(self) -> bool:
        return bool(getattr(self._conn, "peer_closed", False))

    def receive(self, timeout_s: float) -> list[Any]:
        """Every message that arrives within `timeout_s` (returns as soon as some have)."""
        messages: list[Any] = []
        try:
            self._conn.select(timeout_s)
            while (message := self._conn.recv_msg()) is not None:
                if message.get_type() != "BAD_DATA":
                    messages.append(message)
                if len(messages) >= 200:
                    break
        except (OSError, ValueError):
            if hasattr(self._conn, "peer_closed"):
                self._conn.peer_closed = True
        return messages

    def _write(self, build: Any, *args: Any) -> None:
        with self._write_lock:
            try:
                build(*args)
            except (OSError, ValueError):
                pass  # a dead or full link: the heartbeat watch notices and reopens it

    def heartbeat(self) -> None:
        self._write(self._conn.mav.heartbeat_send, MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def command_long(self, system_id: int, command: int, *params: float, component: int = 1) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self._write(self._conn.mav.command_long_send, system_id, component, command, 0, *p)

    def set_message_interval(self, system_id: int, message_id: int, rate_hz: float) -> None:
        self.command_long(system_id, MAV_CMD_SET_MESSAGE_INTERVAL, float(message_id), 1e6 / rate_hz, 0.0)

    def request_message(self, system_id: int, message_id: int) -> None:
        self.command_long(system_id, MAV_CMD_REQUEST_MESSAGE, float(message_id))

    def velocity_target(
        self, system_id: int, boot_ms: int, vx_mps: float, yaw_rate_radps: float, component: int = 1
    ) -> None:
        """SET_POSITION_TARGET_LOCAL_NED in the body frame: forward speed and yaw rate (clockwise)."""
        self._write(
            self._conn.mav.set_position_target_local_ned_send,
            boot_ms & 0xFFFFFFFF,
            system_id,
            component,
            MAV_FRAME_BODY_NED,
            VELOCITY_YAW_RATE_MASK,
            0.0,
            0.0,
            0.0,
            vx_mps,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            yaw_rate_radps,
        )

    def close(self) -> None:
        with self._write_lock:
            try:
                self._conn.close()
            except OSError:
                pass


def rover_mode_name(custom_mode: int) -> str:
    """ArduPilot Rover's name for a custom mode number (HOLD, GUIDED, ...)."""
    names: dict[int, str] = mavutil.mode_mapping_bynumber(MAV_TYPE_GROUND_ROVER) or {}
    return names.get(custom_mode, f"MODE{custom_mode}")
