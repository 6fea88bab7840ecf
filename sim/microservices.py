"""The SITL rover's MAVLink microservices besides commands: the parameter protocol (list, read,
set), the mission protocol (home as item 0, guided fly-to items, uploads refused) and MAVFTP,
as ArduRover 4.7 answers them (the README's "The SITL rover").
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim import ftp
from sim.autopilot import RoverAutopilot
from sim.endpoint import Client, Endpoint
from sim.rover_params import ParamTable
from sim.telemetry import Telemetry

GLOBAL_FRAMES = frozenset({0, 3, 5, 6, 10, 11})
"""MAV_FRAME_GLOBAL(_INT), _RELATIVE_ALT(_INT), _TERRAIN_ALT(_INT): latitude and longitude."""

FlyTo = Callable[[float, float, "float | None", float], bool]
"""fly_to(lat_deg, lon_deg, speed_mps or None, now_s): GUIDED's goal set, or False."""

KINDS = frozenset(
    {
        "PARAM_REQUEST_LIST",
        "PARAM_REQUEST_READ",
        "PARAM_SET",
        "MISSION_REQUEST_LIST",
        "MISSION_REQUEST_INT",
        "MISSION_REQUEST",
        "MISSION_COUNT",
        "MISSION_CLEAR_ALL",
        "MISSION_ITEM_INT",
        "MISSION_ITEM",
        "FILE_TRANSFER_PROTOCOL",
    }
)
"""The messages `Microservices.received` answers."""


class Microservices:
    """Parameters, missions and files: what a ground station asks of the rover's storage."""

    def __init__(
        self,
        autopilot: RoverAutopilot,
        params: ParamTable,
        telemetry: Telemetry,
        endpoint: Endpoint,
        fly_to: FlyTo,
    ) -> None:
        self.autopilot = autopilot
        self.params = params
        self.telemetry = telemetry
        self.endpoint = endpoint
        self._fly_to = fly_to

    def received(self, client: Client, message: Any, now_s: float) -> None:
        """Answer one message whose type is in KINDS."""
        kind = message.get_type()
        send = self.endpoint.send
        if kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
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


def _param_name(raw: Any) -> str:
    text = raw.decode(errors="replace") if isinstance(raw, bytes | bytearray) else str(raw)
    return text.split("\0", 1)[0]
