"""`fleet sim` from a config: the one-process simulator (`sim.world`) given the fleet's values.

The simulator takes explicit values and a recorder; this module reads them from the config and
writes what the leader would announce (the mission, and each scheduled formation command
`SCHEDULE_LEAD_S` before it starts, as the leader publishes it) before the run.
"""

from __future__ import annotations

from collections.abc import Callable

from fleet.config import FleetConfig
from fleet.contract.keys import Keys
from fleet.contract.wire import SCHEDULE_LEAD_S, Mission
from fleet.runtime.commands import to_message
from sim.world import Recorder, SimResult, World, run


def world_of(config: FleetConfig) -> World:
    """Everything the simulator needs from the config."""
    return World(
        fleet=config.fleet.name,
        levels=config.level_specs(),
        path=config.leader.build(),
        gains=config.gains.build(),
        rest=config.rest.build(),
        limits=config.robot.limits(),
        start_poses=config.start_poses,
        schedule=tuple(config.schedule_commands(0.0)),
        rate_hz=config.fleet.rate_hz,
        safety=config.safety.limits(config.robot) if config.safety.on(config.robot) else None,
        sensing_radius_m=config.safety.sensing_radius_m,
        world_map=config.world_map,
        planner=config.planner_settings() if config.planning else None,
    )


def simulate(
    config: FleetConfig,
    duration_s: float,
    t0_s: float,
    recording: Recorder | None = None,
    progress: Callable[[float], None] | None = None,
) -> SimResult:
    """Run the fleet for `duration_s` of simulated time starting at UNIX time `t0_s`."""
    world = world_of(config)
    if recording is not None:
        keys = Keys(config.fleet.name)
        recording.write(keys.mission, Mission(t0=t0_s), t0_s)
        for level, command in world.commands(t0_s):
            publish_s = max(t0_s, command.start_s - SCHEDULE_LEAD_S)
            recording.write(keys.formation(level), to_message(command), publish_s)
    return run(world, duration_s, t0_s, recording, progress)
