"""Choosing a robot's bridge from `[bridge] kind`.

`sitl` and `mavlink` build the same MAVLink bridge: a SITL rover started by `fleet launch` is
reached exactly as a real one, at `[bridge] url` (or the robot's override) with its system id.
"""

from __future__ import annotations

from bridges.sim import SimBridge
from fleet.config import FleetConfig
from fleet.contract.bridge import Bridge, BridgeError, Clock
from fleet.core.hierarchy import Label
from fleet.core.unicycle import VehicleLimits


def make_bridge(config: FleetConfig, label: Label, clock: Clock) -> Bridge:
    robot = config.formation().hierarchy.by_label(label)
    kind = config.bridge.kind
    if kind == "sim":
        limits = VehicleLimits(config.robot.max_speed_mps, config.robot.max_omega_radps)
        return SimBridge(config.start_pose(robot.number), limits, clock)
    if kind in ("sitl", "mavlink"):
        return make_mavlink_bridge(config, label, clock)
    raise NotImplementedError(f"bridge kind {kind!r} is not available")


def make_mavlink_bridge(config: FleetConfig, label: Label, clock: Clock) -> Bridge:
    """The MAVLink bridge for one robot: its url, system id and signing key from `[bridge]`."""
    from bridges.mavlink import MavlinkBridge
    from bridges.mavlink.frames import Datum
    from bridges.mavlink.signing import SigningKeyError, fleet_key

    table = config.bridge
    number = config.formation().hierarchy.by_label(label).number
    override = table.robots.get(label.key())
    system_id = override.system_id if override is not None and override.system_id is not None else table.system_id
    try:
        key = fleet_key(config)
    except SigningKeyError as error:
        raise BridgeError(str(error)) from None
    datum = Datum(*config.fleet.datum)
    external_leader = number == 0 and config.leader.path == "external"
    return MavlinkBridge(
        table.url_for(number, label), system_id, table, datum, signing_key=key, clock=clock, drive=not external_leader
    )
