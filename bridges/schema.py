"""The `[bridge]` table: how agents reach their vehicles, owned by the bridges.

`sim` is the in-process unicycle (`bridges.sim`); `sitl` and `mavlink` are the MAVLink bridge
(`bridges.mavlink`), whose link settings make up the rest of the table.
"""

# The tables derive from fleet.contract.schema.Table, a pydantic model that ruff cannot see across
# files: their list and dict defaults are copied per instance by pydantic, not shared (RUF012).
# ruff: noqa: RUF012

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, field_validator

from fleet.contract.schema import NonNegativeFloat, PositiveFloat, Table
from fleet.core.hierarchy import Label

SIGNING_KEY_ENV = "FLEET_MAVLINK_SIGNING_KEY"
"""The environment variable that holds the MAVLink signing key when the config does not."""


class BridgeRobotTable(Table):
    """Per-robot overrides of the MAVLink link, keyed by the robot's label "L/I/J"."""

    url: str | None = None
    system_id: Annotated[int, Field(ge=1, le=255)] | None = None


class BridgeTable(Table):
    """How agents reach their vehicles. `sim`: in-process unicycle; `sitl`: `fleet launch` also
    starts SITL rovers; `mavlink`: existing vehicles (real rovers or any SITL) at `url`."""

    kind: Literal["sim", "sitl", "mavlink"] = "sim"
    url: str = "tcp:127.0.0.1:{port}"
    """pymavlink connection string; {port} = base_port + 10 × robot number, {id} = robot number."""
    base_port: Annotated[int, Field(ge=1, le=65535)] = 5760
    system_id: Annotated[int, Field(ge=1, le=255)] = 1
    """The vehicle's MAVLink system id (ArduPilot SITL uses 1 on every instance)."""
    robots: dict[str, BridgeRobotTable] = {}
    connect_timeout_s: PositiveFloat = 15.0
    arm_timeout_s: PositiveFloat = 90.0
    """How long to keep retrying to arm while the autopilot refuses (pre-arm checks)."""
    silent_after_s: PositiveFloat = 2.0
    """No heartbeat for this long: the vehicle is reported lost and the link is reopened."""
    on_stop: Literal["hold", "disarm", "none"] = "hold"
    telemetry_hz: PositiveFloat = 25.0
    trim_s: NonNegativeFloat = 0.0
    """Time constant of the control step's trim of a vehicle's steady mismatch (fleet.runtime.vehicle_response);
    0: off, the paper's law untouched. ArduRover SITL: 5 (docs/ardurover.md)."""
    lead_s: NonNegativeFloat = 0.0
    """The vehicle's dead time: the control step steers the pose it will have this long after now onto the
    virtual leader of then (fleet.core.vehicle_model); 0: off. ArduRover SITL: 0.12 (docs/ardurover.md)."""
    speed_lag_s: NonNegativeFloat = 0.0
    """The time constant with which the vehicle's speed follows a command, undone by the control step; 0: off.
    ArduRover SITL: 0.22."""
    turn_lag_s: NonNegativeFloat = 0.0
    """The same for its turn rate. ArduRover SITL: 0.05."""
    steer_by: Literal["heading", "course"] = "heading"
    """The angle the control step takes for the unicycle's θ: the vehicle's heading (the paper's), or its
    course over ground while it moves (for a vehicle that slips: ArduRover's skid-steered rover, whose
    course runs 1 to 4° off its heading as it turns; docs/ardurover.md)."""
    signing_key: str | None = Field(default=None, pattern=r"^[0-9a-fA-F]{64}$")
    """MAVLink 2 signing key, 64 hex digits; else taken from $FLEET_MAVLINK_SIGNING_KEY if set."""

    @field_validator("robots")
    @classmethod
    def _labels(cls, value: dict[str, BridgeRobotTable]) -> dict[str, BridgeRobotTable]:
        for key in value:
            Label.parse(key)
        return value

    def port_for(self, number: int) -> int:
        return self.base_port + 10 * number

    def url_for(self, number: int, label: Label) -> str:
        override = self.robots.get(label.key())
        template = override.url if override is not None and override.url else self.url
        return template.format(port=self.port_for(number), id=number)

    def system_id_for(self, label: Label) -> int:
        """The robot's MAVLink system id: its `[bridge.robots."L/I/J"]` override, else `system_id`."""
        override = self.robots.get(label.key())
        return override.system_id if override is not None and override.system_id is not None else self.system_id
