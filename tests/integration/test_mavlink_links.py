"""The MAVLink bridge over the links a rover's computer uses, driving the SITL rover: a serial
line (a pseudo-terminal pair relayed to the rover's TCP port, `serial:DEVICE:BAUD`) and UDP in
both directions (`udpin:` and `udpout:`, as mavlink-router and MAVProxy forward). TCP is
tests/integration/test_mavlink_bridge.py."""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
from fleet_harness import free_tcp_port
from mavlink_relays import PtyRelay, UdpRelay
from test_mavlink_bridge import LEADER, config_for, drive, rover, wait_state

from bridges.mavlink.bridge import MavlinkBridge
from bridges.mavlink.connection import parse_serial_url
from fleet.config import FleetConfig
from fleet.runtime.bridge_factory import make_bridge

pytestmark = pytest.mark.integration


def with_url(config: FleetConfig, url: str) -> FleetConfig:
    return config.model_copy(update={"bridge": config.bridge.model_copy(update={"url": url})})


@pytest.mark.parametrize("link", ["serial", "udpin", "udpout"])
def test_the_bridge_drives_the_sitl_rover_over(link: str, tmp_path: Path) -> None:
    path, config = config_for(tmp_path)
    with rover(tmp_path, path, config):
        rover_port = config.bridge.port_for(0)
        if link == "serial":
            relay: PtyRelay | UdpRelay = PtyRelay(rover_port)
            url = f"serial:{relay.device}:57600"
            assert parse_serial_url(url) == (relay.device, 57600)
        elif link == "udpin":
            bridge_port = free_tcp_port()  # a free number; UDP and TCP ports are separate, and loopback is quiet
            relay = UdpRelay(rover_port, bridge_port=bridge_port)
            url = f"udpin:127.0.0.1:{bridge_port}"
        else:
            relay = UdpRelay(rover_port)
            url = f"udpout:127.0.0.1:{relay.port}"
        relay.start()
        bridge = make_bridge(with_url(config, url), LEADER, time.time)
        assert isinstance(bridge, MavlinkBridge)
        try:
            bridge.start()
            wait_state(bridge, "ok", 20.0)
            health = bridge.health()
            assert (health.mode, health.armed) == ("GUIDED", True), health
            poses = drive(bridge, 1.0, 0.0, 3.0)
        finally:
            bridge.stop()
            relay.close()
    assert len(poses) > 30, f"only {len(poses)} poses in 3 s at 25 Hz telemetry over {url}"
    travelled = math.hypot(poses[-1].x_m - poses[0].x_m, poses[-1].y_m - poses[0].y_m)
    assert travelled > 1.5, f"drove {travelled:.2f} m in 3 s at 1 m/s over {url}"
    assert relay.to_rover_bytes > 0 and relay.from_rover_bytes > 0


def test_a_serial_url_names_its_bad_baud_rate() -> None:
    with pytest.raises(ValueError, match="baud rate 'fast'"):
        parse_serial_url("serial:/dev/ttyUSB0:fast")
    assert parse_serial_url("serial:/dev/ttyUSB0") == ("/dev/ttyUSB0", 115200)
