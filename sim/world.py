"""`fleet sim`: the whole fleet in one process with no network, the ideal reference run.

The same core and the same vehicle integrator as the agents, but every robot sees its exact
virtual leader at the exact instant: no latency, no extrapolation, no lost samples. Times are
one simulated clock that begins at the wall-clock time the run starts, so a recording of a sim
reads like a recording of a live fleet.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fleet.config import FleetConfig
from fleet.contract.keys import Keys
from fleet.contract.wire import Mission, Pose, Reference
from fleet.core.arrays import Array
from fleet.core.formation import Formation
from fleet.core.steering import steer
from fleet.core.unicycle import VehicleLimits, VehicleState, step
from fleet.observe.record import Recording
from fleet.runtime.commands import to_message


@dataclass
class SimResult:
    """Time series of a run: t (T,), poses (T, N, 3) as x, y, θ, slots (T, N, 2)."""

    t_s: Array
    poses: Array
    slots: Array

    def formation_error_m(self) -> Array:
        """Distance of every robot from its slot, shape (T, N)."""
        return np.linalg.norm(self.poses[:, :, :2] - self.slots, axis=-1)


def limits_of(config: FleetConfig) -> VehicleLimits:
    return VehicleLimits(config.robot.max_speed_mps, config.robot.max_omega_radps)


def start_poses(config: FleetConfig, formation: Formation) -> Array:
    """Every robot's `FleetConfig.start_pose` at once, shape (N, 3): one pass of T over the fleet
    instead of one per robot (which rebuilt the formation each time, quadratic in N).

    `formation` must hold no commands yet, like the fresh one `start_pose` builds.
    """
    _, poses = formation.virtual_leaders(config.leader.build().at(0.0), t_s=0.0)
    starts = np.stack([poses.x_m, poses.y_m, poses.theta_rad], axis=-1).astype(np.float64)
    starts[1:] += np.asarray(config.sim.start_error, dtype=np.float64)
    return starts


def simulate(
    config: FleetConfig,
    duration_s: float,
    t0_s: float,
    recording: Recording | None = None,
    progress: Callable[[float], None] | None = None,
) -> SimResult:
    """Run the fleet for `duration_s` of simulated time starting at UNIX time `t0_s`."""
    formation = config.formation()
    hierarchy = formation.hierarchy
    path = config.leader.build()
    gains = config.gains.build()
    rest = config.rest.build()
    limits = limits_of(config)
    keys = Keys(config.fleet.name)
    labels = [robot.label for robot in hierarchy.robots]
    starts = start_poses(config, formation)
    state = VehicleState.at(starts[:, 0], starts[:, 1], starts[:, 2])
    commands = config.schedule_commands(t0_s)
    for level, command in commands:
        formation.timeline(level).add(command)
    if recording is not None:
        recording.write(keys.mission, Mission(t0=t0_s), t0_s)
        for level, command in commands:
            publish_s = max(t0_s, command.start_s - 1.0)
            recording.write(keys.formation(level), to_message(command), publish_s, publish_s)

    period = config.period_s
    steps = int(round(duration_s / period))
    times = np.empty(steps + 1)
    poses = np.empty((steps + 1, len(hierarchy), 3))
    slots = np.empty((steps + 1, len(hierarchy), 2))
    for k in range(steps + 1):
        elapsed = k * period
        t = t0_s + elapsed
        times[k] = t
        poses[k, :, 0], poses[k, :, 1], poses[k, :, 2] = state.x_m, state.y_m, state.theta_rad
        points, targets = formation.virtual_leaders(path.at(elapsed), t, poses[k, :, 0:2])
        v, omega, _ = steer(state.x_m, state.y_m, state.theta_rad, targets, gains, rest)
        slots[k] = points.position_m
        if recording is not None:
            _record_step(recording, keys, labels, t, state, points, targets)
        if progress is not None and k % max(1, int(config.fleet.rate_hz)) == 0:
            progress(elapsed)
        if k < steps:
            step(state, v, omega, period, limits)
    return SimResult(times, poses, slots)


def _record_step(
    recording: Recording, keys: Keys, labels: list, t: float, state: VehicleState, points, targets
) -> None:  # type: ignore[no-untyped-def]
    for n, label in enumerate(labels):
        recording.write(
            keys.pose(label),
            Pose(
                t=t,
                x=float(state.x_m[n]),
                y=float(state.y_m[n]),
                theta=float(state.theta_rad[n]),
                v=float(state.v_mps[n]),
                omega=float(state.omega_radps[n]),
            ),
            t,
        )
        recording.write(
            keys.reference(label),
            Reference(
                t=t,
                x=float(points.position_m[n, 0]),
                y=float(points.position_m[n, 1]),
                vx=float(points.velocity_mps[n, 0]),
                vy=float(points.velocity_mps[n, 1]),
                ax=float(points.acceleration_mps2[n, 0]),
                ay=float(points.acceleration_mps2[n, 1]),
                theta=float(targets.theta_rad[n]),
                v=float(targets.v_mps[n]),
                omega=float(targets.omega_radps[n]),
            ),
            t,
        )
