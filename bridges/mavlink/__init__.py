"""The MAVLink bridge (ArduPilot Rover in GUIDED): pymavlink lives in this package only."""

from bridges.mavlink.bridge import MavlinkBridge

__all__ = ["MavlinkBridge"]
