"""The `[sim]` and `[sitl]` tables, owned by the simulated vehicles."""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import Field

from fleet.contract.schema import FiniteFloat, NonNegativeFloat, PositiveFloat, Table
from fleet.core.unicycle import VehicleLimits
from sim.autopilot import INIT_S, RoverSettings
from sim.ekf import DEFAULT_READY_S
from sim.faults import FaultSettings


class SimTable(Table):
    start_error: tuple[FiniteFloat, FiniteFloat, FiniteFloat] = (0.0, 0.0, 0.0)
    """Every follower starts this far (dx, dy, dθ) from its slot."""


class SitlTable(Table):
    """The SITL rover's vehicle model and the faults it can inject."""

    max_accel_mps2: PositiveFloat = 2.0
    time_constant_s: NonNegativeFloat = 0.15
    """First-order response of speed and turn rate to their targets."""
    turn_time_constant_s: NonNegativeFloat | None = None
    """The turn rate's own response, when it differs (ArduRover SITL: 0.05 s against 0.22 s for its speed,
    docs/ardurover.md); unset: `time_constant_s`."""
    position_noise_m: NonNegativeFloat = 0.0
    latency_s: NonNegativeFloat = 0.0
    packet_loss: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.0
    prearm_delay_s: NonNegativeFloat = 0.0
    """Arming is refused (with a PreArm STATUSTEXT) for this long after start."""
    ekf_ready_s: NonNegativeFloat = DEFAULT_READY_S
    """Seconds after start until the EKF uses GPS ("EKF3 IMU0 is using GPS"), as ArduRover's about
    40 s: arming and GUIDED are refused until then. Tests and quick runs set a small value."""
    wp_radius_m: PositiveFloat = 2.0
    """WP_RADIUS: a fly-to or position target counts as reached this close."""
    init_s: NonNegativeFloat = INIT_S
    """Seconds the rover says INITIALISING from its first connection, as ArduRover's 2.3 s: a mode asked
    for then is taken, and replaced by MANUAL when the start-up ends; arming is refused."""
    dead_time_s: NonNegativeFloat = 0.0
    """A velocity target acts this long after it arrives (ArduRover SITL measured about 0.1 s,
    docs/ardurover.md); 0: at once."""
    slip_deg: FiniteFloat = 0.0
    slip_deg_per_radps: FiniteFloat = 0.0
    """The course runs `slip_deg` + `slip_deg_per_radps` × ω left of the heading, as ArduRover's skid-steered
    rover does (about 1.5 and 2.5, docs/ardurover.md); 0: the vehicle moves along its heading."""
    require_signing: bool = False
    """Refuse unsigned commands; the key is `[bridge] signing_key` or $FLEET_MAVLINK_SIGNING_KEY."""
    physics_hz: PositiveFloat = 100.0
    seed: int = 0

    def rover_settings(self, limits: VehicleLimits) -> RoverSettings:
        """The rover's autopilot settings: the vehicle's speed and turn-rate limits, this table's dynamics."""
        return RoverSettings(
            max_speed_mps=limits.max_speed_mps,
            max_omega_radps=limits.max_omega_radps,
            max_accel_mps2=self.max_accel_mps2,
            time_constant_s=self.time_constant_s,
            turn_time_constant_s=self.turn_time_constant_s,
            physics_hz=self.physics_hz,
            prearm_delay_s=self.prearm_delay_s,
            ekf_ready_s=self.ekf_ready_s,
            wp_radius_m=self.wp_radius_m,
            init_s=self.init_s,
            dead_time_s=self.dead_time_s,
            slip_rad=math.radians(self.slip_deg),
            slip_rad_per_radps=math.radians(self.slip_deg_per_radps),
        )

    def fault_settings(self) -> FaultSettings:
        return FaultSettings(self.position_noise_m, self.latency_s, self.packet_loss)
