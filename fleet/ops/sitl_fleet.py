"""`fleet sitl CONFIG`: SITL rovers from the fleet config, one process per robot, supervised.

`run_rover` is `fleet sitl CONFIG --robot L/I/J`: it reads the config into the rover's
`SitlSpec` and serves it in the foreground. `run_sitl_fleet` starts one such process per robot;
a rover that exits on its own takes the others down with it (a fleet missing a vehicle is not
one to fly); SIGTERM or SIGINT stops them all, and nothing outlives the supervisor.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

from bridges.mavlink.signing import SigningKeyError
from bridges.schema import SIGNING_KEY_ENV
from fleet.config import ConfigError, FleetConfig
from fleet.core.hierarchy import Label
from fleet.ops.launch import Supervisor, fleet_command
from sim import sitl

log = logging.getLogger("fleet.ops.sitl_fleet")


def sitl_spec(config: FleetConfig, label: Label) -> sitl.SitlSpec:
    """Everything rover `label` takes from the fleet config; ConfigError names what is wrong."""
    robot = next((r for r in config.hierarchy.robots if r.label == label), None)
    if robot is None:
        raise ConfigError(f"no robot {label} in fleet {config.fleet.name}")
    table = config.sitl
    key = None
    if table.require_signing:
        try:
            key = config.mavlink_signing_key()
        except SigningKeyError as error:
            raise ConfigError(str(error)) from None
        if key is None:
            raise ConfigError(f"sitl.require_signing: needs bridge.signing_key or ${SIGNING_KEY_ENV} (64 hex digits)")
    return sitl.SitlSpec(
        label,
        robot.number,
        config.bridge.port_for(robot.number),
        config.bridge.system_id_for(label),
        config.start_pose(robot.number),
        config.fleet.datum,
        table.rover_settings(config.robot.limits()),
        table.fault_settings(),
        table.seed,
        key,
    )


def run_rover(config: FleetConfig, label: Label, stop: threading.Event) -> None:
    """`fleet sitl CONFIG --robot L/I/J`: one rover in the foreground until `stop` is set."""
    sitl.run_rover(sitl_spec(config, label), stop)


def run_sitl_fleet(config: FleetConfig, config_path: str, stop: threading.Event, log_dir: Path | None = None) -> int:
    """Run every robot's SITL rover until `stop`; 0 when stopped, 1 when a rover died."""
    supervisor = Supervisor(log_dir or Path("out") / f"{config.fleet.name}-sitl-logs")
    status = 0
    try:
        for robot in config.hierarchy.robots:
            supervisor.start(f"sitl-{robot.label}", fleet_command("sitl", config_path, "--robot", str(robot.label)))
            log.info("rover %s on tcp:127.0.0.1:%d", robot.label, config.bridge.port_for(robot.number))
        log.info("%d rovers up; logs in %s", len(supervisor.children), supervisor.log_dir)
        while not stop.is_set():
            exited = supervisor.exited()
            if exited:
                for child in exited:
                    log.error("%s exited with %s:\n%s", child.name, child.process.returncode, child.tail())
                status = 1
                break
            stop.wait(0.2)
    finally:
        supervisor.stop_all()
    log.info("every rover has stopped")
    return status
