"""Choosing a robot's bridge from `[bridge] kind`."""

from __future__ import annotations

from bridges.base import Bridge, Clock
from bridges.sim import SimBridge
from fleet.config import FleetConfig
from fleet.formation.hierarchy import Label
from sim.vehicle import VehicleLimits


def make_bridge(config: FleetConfig, label: Label, clock: Clock) -> Bridge:
    robot = config.formation().hierarchy.by_label(label)
    kind = config.bridge.kind
    if kind == "sim":
        limits = VehicleLimits(config.robot.max_speed_mps, config.robot.max_omega_radps)
        return SimBridge(config.start_pose(robot.number), limits, clock)
    raise NotImplementedError(f"bridge kind {kind!r} is not available yet")
