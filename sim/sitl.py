"""The SITL rover: one simulated ArduPilot Rover behind TCP 127.0.0.1:(base_port + 10 × number).

`SitlRover` puts together the parts: the endpoint (`sim.endpoint`: sockets, clients, signing,
delay lines), the dispatch (`sim.dispatch`: MAVLink messages to and from the autopilot) and the
pure autopilot, faults and parameters beside them. pymavlink stays in the endpoint and the
MAVLink modules (dispatch, telemetry, microservices).
What a rover takes from the fleet config arrives as a `SitlSpec` (built in `fleet.ops.sitl_fleet`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from fleet.core.hierarchy import Label
from sim.autopilot import RoverAutopilot, RoverSettings
from sim.dispatch import Dispatch
from sim.endpoint import HOST, Endpoint
from sim.faults import Faults, FaultSettings
from sim.rover_params import ParamTable, rover_params
from sim.signing_state import SigningState
from sim.telemetry import DEFAULT_RATES_S, Telemetry

log = logging.getLogger("sim.sitl")


@dataclass(frozen=True)
class SitlSpec:
    """Everything one rover takes from the fleet config."""

    label: Label
    number: int
    port: int
    system_id: int
    start_pose_enu: tuple[float, float, float]
    datum_deg: tuple[float, float]
    settings: RoverSettings
    faults: FaultSettings
    seed: int
    signing_key: bytes | None
    signing_state_path: Path | None = None
    """Where the vehicle keeps its signing timestamps across restarts; None: `default_state_path`."""

    def default_state_path(self) -> Path:
        """out/sitl-state/<robot>-<port>.signing.json, beside the rovers' default log folders."""
        return Path("out") / "sitl-state" / f"{self.label.key().replace('/', '-')}-{self.port}.signing.json"


class SitlRover:
    """One simulated ArduPilot Rover behind a TCP port. `serve(stop)` runs until `stop` is set."""

    def __init__(
        self, spec: SitlSpec, clock: Callable[[], float] = time.monotonic, wall_clock: Callable[[], float] = time.time
    ) -> None:
        self.spec = spec
        self.autopilot = RoverAutopilot(spec.start_pose_enu, spec.settings, clock())
        self.faults = Faults(spec.faults, spec.seed, spec.number)
        settings = spec.settings
        self.params: ParamTable = rover_params(
            spec.system_id,
            settings.max_speed_mps,
            settings.max_omega_radps,
            settings.max_accel_mps2,
            settings.wp_radius_m,
        )
        self.signing_state = SigningState(spec.signing_state_path or spec.default_state_path())
        self.endpoint = Endpoint(
            str(spec.label),
            spec.port,
            spec.system_id,
            DEFAULT_RATES_S,
            self.faults,
            spec.signing_key,
            clock,
            wall_clock,
            self.signing_state,
        )
        telemetry = Telemetry(
            self.autopilot, self.params, self.faults, spec.datum_deg, f"{spec.label}:{spec.port}", wall_clock
        )
        self.dispatch = Dispatch(self.autopilot, self.params, telemetry, self.endpoint, wall_clock)

    def bind(self) -> None:
        self.endpoint.bind()

    def serve(self, stop: threading.Event) -> None:
        self.endpoint.serve(stop, self.dispatch)


def run_rover(spec: SitlSpec, stop: threading.Event) -> None:
    """One rover in the foreground until `stop` is set."""
    rover = SitlRover(spec)
    rover.bind()
    x_m, y_m, theta_rad = spec.start_pose_enu
    log.info(
        "rover %s (number %d, system %d) listening on tcp:%s:%d; starts at x=%.2f y=%.2f m, theta=%.3f rad%s",
        spec.label,
        spec.number,
        spec.system_id,
        HOST,
        spec.port,
        x_m,
        y_m,
        theta_rad,
        ", signing required" if spec.signing_key is not None else "",
    )
    rover.serve(stop)
    log.info("rover %s stopped", spec.label)
