"""A tiny stand-in for an ArduPilot Rover on one TCP port, for fast tests of the MAVLink bridge
(the real test vehicle is `fleet sitl`). It integrates an ideal unicycle from the GUIDED
body-frame targets, refuses to arm for `prearm_delay_s`, and can fall silent on request."""

from __future__ import annotations

import math
import os
import socket
import threading
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

mavutil.set_dialect("ardupilotmega")
mav = mavutil.mavlink


class FakeRover:
    def __init__(
        self,
        origin_deg: tuple[float, float],
        start_ned: tuple[float, float, float] = (0.0, 0.0, 0.0),
        prearm_delay_s: float = 0.0,
    ) -> None:
        self.listener = socket.socket()
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(1)
        self.port = self.listener.getsockname()[1]
        self.origin_deg = origin_deg
        self.north, self.east, self.yaw = start_ned
        self.v, self.yaw_rate = 0.0, 0.0
        self.mode, self.armed = 0, False
        self.boot = time.monotonic()
        self.prearm_delay_s = prearm_delay_s
        self.silent = threading.Event()
        self.halt = threading.Event()
        self.targets = 0
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.halt.set()
        self.thread.join(5)
        self.listener.close()

    def _serve(self) -> None:
        self.listener.settimeout(0.1)
        while not self.halt.is_set():
            try:
                client, _ = self.listener.accept()
            except TimeoutError:
                continue
            self._session(client)

    def _session(self, client: socket.socket) -> None:
        client.setblocking(False)

        class File:
            def write(self, data: bytes) -> None:
                try:
                    client.send(data)
                except OSError:
                    pass

        link = mav.MAVLink(File(), srcSystem=1, srcComponent=1)
        last = time.monotonic()
        next_hb = next_tel = last
        while not self.halt.is_set():
            now = time.monotonic()
            dt, last = now - last, now
            self.yaw += self.yaw_rate * dt
            self.north += self.v * math.cos(self.yaw) * dt
            self.east += self.v * math.sin(self.yaw) * dt
            if self.silent.is_set():
                time.sleep(0.02)
                try:
                    client.recv(4096)
                except OSError:
                    pass
                continue
            try:
                data = client.recv(4096)
                if data == b"":
                    client.close()
                    return
            except BlockingIOError:
                data = b""
            except OSError:
                return
            for message in link.parse_buffer(data) or []:
                self._on(link, message)
            boot_ms = int((now - self.boot) * 1000)
            if now >= next_hb:
                next_hb = now + 1.0
                base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
                link.heartbeat_send(mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, 4)
            if now >= next_tel:
                next_tel = now + 0.04
                vn, ve = self.v * math.cos(self.yaw), self.v * math.sin(self.yaw)
                link.local_position_ned_send(boot_ms, self.north, self.east, 0.0, vn, ve, 0.0)
                link.attitude_send(
                    boot_ms, 0.0, 0.0, math.atan2(math.sin(self.yaw), math.cos(self.yaw)), 0.0, 0.0, self.yaw_rate
                )
            time.sleep(0.005)

    def _on(self, link: mav.MAVLink, message: mav.MAVLink_message) -> None:
        kind = message.get_type()
        if kind == "COMMAND_LONG":
            result = mav.MAV_RESULT_ACCEPTED
            if message.command == mav.MAV_CMD_DO_SET_MODE:
                self.mode = int(message.param2)
            elif message.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                if message.param1 == 1 and time.monotonic() - self.boot < self.prearm_delay_s:
                    link.statustext_send(mav.MAV_SEVERITY_CRITICAL, b"PreArm: fake rover not ready")
                    result = mav.MAV_RESULT_FAILED
                else:
                    self.armed = message.param1 == 1
            elif (
                message.command == mav.MAV_CMD_REQUEST_MESSAGE
                and int(message.param1) == mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
            ):
                link.gps_global_origin_send(int(self.origin_deg[0] * 1e7), int(self.origin_deg[1] * 1e7), 0)
            link.command_ack_send(message.command, result)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED" and self.mode == 15 and self.armed:
            self.targets += 1
            self.v, self.yaw_rate = message.vx, message.yaw_rate
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self.targets += 1
        if self.mode == 4:
            self.v, self.yaw_rate = 0.0, 0.0
