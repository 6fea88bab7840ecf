"""`fleet sim`: the whole fleet in one process with no network, the ideal reference run.

The same core and the same vehicle integrator as the agents, but every robot sees its exact
virtual leader at the exact instant: no latency, no extrapolation, no lost samples. Times are
one simulated clock that begins at the wall-clock time the run starts, so a recording of a sim
reads like a recording of a live fleet.

The simulator takes everything as explicit values (`World`, built from a config above it) and
writes to a recorder it is given, so it stands on the core and the wire contract alone.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from fleet.contract.keys import Keys
from fleet.contract.wire import Message, Pose, reference_message
from fleet.core.arrays import Array
from fleet.core.formation import Formation, Heading, LevelSpec
from fleet.core.paths import LeaderPath, LeaderState
from fleet.core.steering import RestPolicy, steer
from fleet.core.timeline import FormationCommand
from fleet.core.tracking import Gains
from fleet.core.unicycle import VehicleLimits, VehicleState, step


class Recorder(Protocol):
    """Where a run's messages go (`fleet.observe.record.Recording` is one)."""

    def write(self, key: str, message: Message, log_time_s: float, publish_time_s: float | None = None, /) -> None: ...


@dataclass(frozen=True)
class World:
    """Everything one run needs: the fleet's formation, its leader's path, the control law and
    the vehicles, with the formation schedule in seconds from the fleet's start."""

    fleet: str
    levels: tuple[LevelSpec, ...]
    path: LeaderPath
    gains: Gains
    rest: RestPolicy
    limits: VehicleLimits
    start_poses: Array
    """(N, 3): x, y, θ of every robot at the start."""
    schedule: tuple[tuple[int, FormationCommand], ...]
    """(level, command) pairs, each command's start in seconds after the fleet's start."""
    rate_hz: float

    def commands(self, t0_s: float) -> list[tuple[int, FormationCommand]]:
        """The schedule on the run's clock, for a fleet that starts at `t0_s`."""
        return [(level, FormationCommand(t0_s + c.start_s, c.target, c.duration_s)) for level, c in self.schedule]


@dataclass
class SimResult:
    """Time series of a run: t (T,), poses (T, N, 3) as x, y, θ, slots (T, N, 2)."""

    t_s: Array
    poses: Array
    slots: Array

    def formation_error_m(self) -> Array:
        """Distance of every robot from its slot, shape (T, N)."""
        return np.linalg.norm(self.poses[:, :, :2] - self.slots, axis=-1)


def start_poses(formation: Formation, leader: LeaderState, start_error: Sequence[float]) -> Array:
    """Where the simulated robots start, shape (N, 3): every slot before the fleet moves (one pass
    of T over the fleet), each follower's moved by `start_error` (dx, dy, dθ).

    `formation` must hold no commands yet.
    """
    _, poses = formation.virtual_leaders(leader, t_s=0.0)
    starts = np.stack([poses.x_m, poses.y_m, poses.theta_rad], axis=-1).astype(np.float64)
    starts[1:] += np.asarray(start_error, dtype=np.float64)
    return starts


def run(
    world: World,
    duration_s: float,
    t0_s: float,
    recorder: Recorder | None = None,
    progress: Callable[[float], None] | None = None,
) -> SimResult:
    """Run the fleet for `duration_s` of simulated time starting at UNIX time `t0_s`.

    The recorder gets what every robot publishes each period (its pose and its reference); the
    leader's announcements (the mission, the schedule) are for the caller to write.
    """
    formation = Formation(world.levels)
    hierarchy = formation.hierarchy
    keys = Keys(world.fleet)
    labels = [robot.label for robot in hierarchy.robots]
    starts = world.start_poses
    state = VehicleState.at(starts[:, 0], starts[:, 1], starts[:, 2])
    for level, command in world.commands(t0_s):
        formation.timeline(level).add(command)

    period = 1.0 / world.rate_hz
    steps = round(duration_s / period)
    times = np.empty(steps + 1)
    poses = np.empty((steps + 1, len(hierarchy), 3))
    slots = np.empty((steps + 1, len(hierarchy), 2))
    for k in range(steps + 1):
        elapsed = k * period
        t = t0_s + elapsed
        times[k] = t
        poses[k, :, 0], poses[k, :, 1], poses[k, :, 2] = state.x_m, state.y_m, state.theta_rad
        leader = world.path.at(elapsed)
        points, targets = formation.virtual_leaders(leader, t, poses[k, :, 0:2])
        v, omega, _ = steer(state.x_m, state.y_m, state.theta_rad, targets, world.gains, world.rest)
        slots[k] = points.position_m
        if recorder is not None:
            heading = Heading(leader.theta_rad, leader.omega_radps, leader.domega_radps2)
            for n, label in enumerate(labels):
                recorder.write(keys.pose(label), _pose(t, state, n), t)
                recorder.write(keys.reference(label), reference_message(t, points, targets, heading, n), t)
        if progress is not None and k % max(1, int(world.rate_hz)) == 0:
            progress(elapsed)
        if k < steps:
            step(state, v, omega, period, world.limits)
    return SimResult(times, poses, slots)


def _pose(t_s: float, state: VehicleState, n: int) -> Pose:
    return Pose(
        t=t_s,
        x=float(state.x_m[n]),
        y=float(state.y_m[n]),
        theta=float(state.theta_rad[n]),
        v=float(state.v_mps[n]),
        omega=float(state.omega_radps[n]),
    )
