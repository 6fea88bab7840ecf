"""`fleet sitl CONFIG`: one `fleet sitl CONFIG --robot L/I/J` process per robot, supervised.

A rover that exits on its own takes the others down with it (a fleet missing a vehicle is not
one to fly); SIGTERM or SIGINT stops them all, and nothing outlives the supervisor.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

from fleet.config import FleetConfig
from fleet.ops.launch import Supervisor, fleet_command

log = logging.getLogger("fleet.ops.sitl_fleet")


def run_sitl_fleet(config: FleetConfig, config_path: str, stop: threading.Event, log_dir: Path | None = None) -> int:
    """Run every robot's SITL rover until `stop`; 0 when stopped, 1 when a rover died."""
    supervisor = Supervisor(log_dir or Path("out") / f"{config.fleet.name}-sitl-logs")
    status = 0
    try:
        for robot in config.formation().hierarchy.robots:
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
