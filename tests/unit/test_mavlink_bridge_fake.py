"""The MAVLink bridge against a tiny in-process rover: handshake, frames, arming retries, loss."""

from __future__ import annotations

import math
import time

import pytest
from fake_rover import FakeRover

from bridges.mavlink.bridge import MavlinkBridge
from bridges.mavlink.frames import Datum
from bridges.schema import BridgeTable
from fleet.contract.bridge import BridgeError

DATUM = Datum(-35.363261, 149.165230)


def bridge_for(rover: FakeRover, **settings: object) -> MavlinkBridge:
    table = BridgeTable(
        kind="mavlink", **{"connect_timeout_s": 3.0, "arm_timeout_s": 5.0, "silent_after_s": 1.0, **settings}
    )
    return MavlinkBridge(f"tcp:127.0.0.1:{rover.port}", 1, table, DATUM)


def test_bridge_drives_a_left_turn_in_the_fleet_frame() -> None:
    origin = DATUM.to_geodetic(5.0, -3.0)
    rover = FakeRover(origin, start_ned=(1.0, 2.0, 0.0))  # facing north, 2 m east and 1 m north of its origin
    bridge = bridge_for(rover)
    try:
        bridge.start()
        assert bridge.health().ok and bridge.health().mode == "GUIDED" and bridge.health().armed
        deadline = time.monotonic() + 3.0
        while (pose := bridge.latest_pose()) is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert pose is not None
        assert (pose.x_m, pose.y_m) == pytest.approx((7.0, -2.0), abs=0.05)
        assert pose.theta_rad == pytest.approx(math.pi / 2, abs=1e-3)
        for _ in range(50):
            bridge.send(1.0, 0.5)
            time.sleep(0.02)
        pose = bridge.latest_pose()
        assert pose is not None
        assert rover.yaw_rate == pytest.approx(-0.5)  # clockwise-positive on the wire
        assert pose.theta_rad > math.pi / 2 + 0.2  # turned left, counter-clockwise
        assert pose.x_m < 7.0  # heading north and turning left goes west
        assert pose.omega_radps == pytest.approx(0.5)
        assert pose.v_mps == pytest.approx(1.0, abs=0.05)
    finally:
        bridge.stop()
        rover.close()
    assert rover.mode == 4 and rover.v == 0.0


def test_arming_retries_until_the_prearm_checks_pass() -> None:
    rover = FakeRover(DATUM.to_geodetic(0.0, 0.0), prearm_delay_s=2.0)
    bridge = bridge_for(rover)
    try:
        started = time.monotonic()
        bridge.start()
        assert time.monotonic() - started >= 1.5
        assert any(text.startswith("PreArm:") for text in bridge.status_texts())
    finally:
        bridge.stop()
        rover.close()


def test_arming_gives_up_after_arm_timeout() -> None:
    rover = FakeRover(DATUM.to_geodetic(0.0, 0.0), prearm_delay_s=30.0)
    bridge = bridge_for(rover, arm_timeout_s=1.5)
    try:
        with pytest.raises(BridgeError, match=r"refused to arm.*PreArm: fake rover not ready"):
            bridge.start()
    finally:
        rover.close()


def test_nobody_listening_fails_within_the_connect_timeout() -> None:
    rover = FakeRover(DATUM.to_geodetic(0.0, 0.0))
    rover.close()
    bridge = bridge_for(rover, connect_timeout_s=1.0)
    started = time.monotonic()
    with pytest.raises(BridgeError, match=f"tcp:127.0.0.1:{rover.port}"):
        bridge.start()
    assert time.monotonic() - started < 3.0


def reader_noticed_the_loss(bridge: MavlinkBridge) -> bool:
    health = bridge.health()
    return health.state == "lost" and health.extra["losses"] == 1.0  # the reader dropped the link


def test_a_silent_vehicle_is_lost_then_reconnected() -> None:
    rover = FakeRover(DATUM.to_geodetic(0.0, 0.0))
    bridge = bridge_for(rover)
    try:
        bridge.start()
        rover.silent.set()
        silenced = time.monotonic()
        # health() says lost as soon as the heartbeat is older than silent_after_s, even before the
        # reader thread notices (it checks between 50 ms reads). Stay silent until the reader has
        # noticed and dropped the link: a heartbeat that came back first would keep the old link.
        while not reader_noticed_the_loss(bridge) and time.monotonic() - silenced < 5.0:
            bridge.send(0.5, 0.0)
            time.sleep(0.02)
        assert reader_noticed_the_loss(bridge), bridge.health()
        assert time.monotonic() - silenced < 1.0 + 1.5
        rover.mode, rover.armed = 4, False
        rover.silent.clear()
        while bridge.health().state != "ok" and time.monotonic() - silenced < 15.0:
            bridge.send(0.5, 0.0)
            time.sleep(0.02)
        assert bridge.health().state == "ok", bridge.health()
        assert bridge.health().extra["connects"] == 2.0
        assert rover.mode == 15 and rover.armed
    finally:
        bridge.stop()
        rover.close()
