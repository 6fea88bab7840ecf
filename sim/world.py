"""`fleet sim`: the whole fleet in one process with no network, the ideal reference run.

The same core and the same vehicle integrator as the agents, but every robot sees its exact
virtual leader at the exact instant: no latency, no extrapolation, no lost samples. Times are
one simulated clock that begins at the wall-clock time the run starts, so a recording of a sim
reads like a recording of a live fleet.

The simulator takes everything as explicit values (`World`, built from a config above it) and
writes to a recorder it is given, so it stands on the core and the wire contract alone.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from fleet.contract.keys import Keys
from fleet.contract.wire import SCHEDULE_LEAD_S, FormationMsg, Message, Pose, plan_message, reference_message
from fleet.core.arrays import Array
from fleet.core.formation import Formation, Heading, LevelSpec
from fleet.core.paths import LeaderPath
from fleet.core.planner.replanner import Decision, PlannerSettings, Replanner
from fleet.core.planner.world_map import WorldMap
from fleet.core.safety import NeighbourList, SafetyLimits, filter_fleet, velocity_agreement_mps
from fleet.core.start import start_poses  # noqa: F401 (sim.world.start_poses, where it used to live)
from fleet.core.steering import RestPolicy, steer
from fleet.core.timeline import FormationCommand, Timeline
from fleet.core.tracking import Gains
from fleet.core.unicycle import VehicleLimits, VehicleState, step


class Recorder(Protocol):
    """Where a run's messages go (`fleet.observe.record.Recording` is one)."""

    def write(self, key: str, message: Message, log_time_s: float, /) -> None: ...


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
    safety: SafetyLimits | None = None
    """The collision-safety filter every robot applies between the law and its vehicle; None: off."""
    sensing_radius_m: float = 3.0
    obstacles_xyr_m: Array = field(default_factory=lambda: np.zeros((0, 3)))
    """(M, 3): x, y, radius of obstacles standing for the whole run."""
    world_map: WorldMap = field(default_factory=WorldMap)
    """The map (discs and polygons) the planner plans through and the safety filter keeps clear of."""
    planner: PlannerSettings | None = None
    """The leader's formation planner (docs/planning.md); None: the shape is the schedule's."""
    appearances: tuple[tuple[float, float, WorldMap], ...] = ()
    """Obstacles that stand only for a while: (from_s, until_s, map) in seconds from the start, as
    obstacles heard on the wire come and go."""

    def map_at(self, elapsed_s: float) -> WorldMap:
        """The map at a time of the run: the standing one and the appearances then."""
        world = self.world_map
        for since_s, until_s, extra in self.appearances:
            if since_s <= elapsed_s < until_s:
                world = world.merged(extra)
        return world

    def commands(self, t0_s: float) -> list[tuple[int, FormationCommand]]:
        """The schedule on the run's clock, for a fleet that starts at `t0_s`."""
        return [(level, FormationCommand(t0_s + c.start_s, c.target, c.duration_s)) for level, c in self.schedule]


@dataclass
class SimResult:
    """Time series of a run: t (T,), poses (T, N, 3) as x, y, θ, slots (T, N, 2)."""

    t_s: Array
    poses: Array
    slots: Array
    closest_m: Array | None = None
    """(T,): the closest pair of robot centres (or robot centre to obstacle edge) each step; with safety."""
    pairs: NDArray[np.int64] | None = None
    """(T, 2): the robots of the closest pair each step (−1 for an obstacle or none); with safety."""
    deadlocks: NDArray[np.int64] | None = None
    """(T,): robots whose deadlock breaker fired each step; with safety."""
    fallbacks: NDArray[np.int64] | None = None
    """(T,): robots in the filter's fallback each step; with safety."""
    decisions: list[Decision] = field(default_factory=list)
    """What the planner decided, in order (only decisions that change something or say why not)."""

    def formation_error_m(self) -> Array:
        """Distance of every robot from its slot, shape (T, N)."""
        return np.linalg.norm(self.poses[:, :, :2] - self.slots, axis=-1)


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
    guard = None if world.safety is None else _Guard(steps + 1, world.sensing_radius_m, world.safety, period)
    planner = None if world.planner is None else _planner(world, formation, t0_s)
    decisions: list[Decision] = []
    world_map = world.world_map
    for k in range(steps + 1):
        elapsed = k * period
        t = t0_s + elapsed
        times[k] = t
        poses[k, :, 0], poses[k, :, 1], poses[k, :, 2] = state.x_m, state.y_m, state.theta_rad
        if world.appearances:
            world_map = world.map_at(elapsed)
        if planner is not None and planner.due(t):
            decision = planner.step(t, elapsed, formation.timelines, world_map)
            planner.apply(decision, t, elapsed)
            _take(decision, formation, keys, recorder)
            if decision.commands or decision.state != "clear" or decision.reason:
                decisions.append(decision)
        leader = world.path.at(elapsed) if planner is None else planner.leader(elapsed)
        points, targets = formation.virtual_leaders(leader, t, poses[k, :, 0:2])
        v, omega, _ = steer(state.x_m, state.y_m, state.theta_rad, targets, world.gains, world.rest)
        slots[k] = points.position_m
        if world.safety is not None and guard is not None:
            measured = np.column_stack((state.v_mps, state.omega_radps)) if guard.limits.reciprocal else None
            obstacles = np.concatenate((world.obstacles_xyr_m.reshape(-1, 3), world_map.discs_xyr_m))
            if world_map.polygons:  # each robot's nearest point of every wall edge near it (docs/planning.md)
                _, nearest = world_map.edge_points(state.x_m, state.y_m, world.sensing_radius_m)
                obstacles = np.concatenate((obstacles, np.column_stack((nearest, np.zeros(len(nearest))))))
            v, omega = guard.filter(k, world, poses[k], v, omega, measured, obstacles)
        if recorder is not None:
            heading = Heading(leader.theta_rad, leader.omega_radps, leader.domega_radps2)
            for n, label in enumerate(labels):
                recorder.write(keys.pose(label), _pose(t, state, n), t)
                recorder.write(keys.reference(label), reference_message(t, points, targets, heading, n), t)
        if progress is not None and k % max(1, int(world.rate_hz)) == 0:
            progress(elapsed)
        if k < steps:
            step(state, v, omega, period, world.limits)
    if guard is None:
        return SimResult(times, poses, slots, decisions=decisions)
    return SimResult(times, poses, slots, guard.closest_m, guard.pairs, guard.deadlocks, guard.fallbacks, decisions)


def _planner(world: World, formation: Formation, t0_s: float) -> Replanner:
    """The leader's planner of a run: its nominal shapes are the levels' and the schedule's."""
    nominal = [Timeline(spec.transform) for spec in world.levels]
    for level, command in world.commands(t0_s):
        nominal[level - 1].add(command)
    if world.planner is None:
        raise ValueError("the world has no planner")
    return Replanner(formation, nominal, world.planner, world.path)


def _take(decision: Decision, formation: Formation, keys: Keys, recorder: Recorder | None) -> None:
    """A decision's commands into every robot's timelines (here, the one formation), and into the recording
    as the leader would publish them."""
    for level, command in decision.commands:
        formation.timeline(level).add(command)
    if recorder is None:
        return
    for level, c in decision.commands:
        message = FormationMsg(
            phi=c.target.phi,
            alpha=c.target.alpha,
            beta=c.target.beta,
            gamma=c.target.gamma,
            start=c.start_s,
            duration=c.duration_s,
            by="planner",
        )
        recorder.write(keys.formation(level), message, min(decision.t_s, c.start_s - SCHEDULE_LEAD_S))
    if decision.commands or decision.state != "clear" or decision.reason:
        recorder.write(keys.plan, plan_message(decision), decision.t_s)


class _Guard:
    """The batched safety filter of a run and what it saw each step.

    It keeps a Verlet list of the robot pairs across steps (`NeighbourList`), so that the pairs are
    searched afresh only when some robot has moved more than half the skin since the last search. With
    `reciprocal` limits every robot's velocities go to the filter, with the δ the robots use at this period
    (the simulator's robots agree exactly; the same rule keeps the run comparable with the agents').
    """

    SKIN_M = 1.0
    """Beyond the sensing radius: a larger skin is rebuilt less often but carries more pairs each step."""

    def __init__(self, steps: int, sensing_radius_m: float, limits: SafetyLimits, period_s: float) -> None:
        if limits.velocity_agreement_mps is None:
            limits = dataclasses.replace(limits, velocity_agreement_mps=velocity_agreement_mps(limits, period_s))
        self.limits = limits
        self.neighbours = NeighbourList(sensing_radius_m, self.SKIN_M)
        self.closest_m = np.full(steps, np.inf)
        self.pairs = np.full((steps, 2), -1, dtype=np.int64)
        self.deadlocks = np.zeros(steps, dtype=np.int64)
        self.fallbacks = np.zeros(steps, dtype=np.int64)

    def filter(
        self,
        k: int,
        world: World,
        poses: Array,
        v: Array,
        omega: Array,
        velocities: Array | None = None,
        obstacles_xyr_m: Array | None = None,
    ) -> tuple[Array, Array]:
        """Every robot's safe (v, ω) at step k; the nominal's own floats where nothing binds. `velocities`
        (N, 2): each robot's v_mps, omega_radps as it drives now, for the reciprocal form."""
        nominal = np.column_stack((np.asarray(v, dtype=np.float64), np.asarray(omega, dtype=np.float64)))
        safe = filter_fleet(
            poses,
            nominal,
            self.limits,
            world.sensing_radius_m,
            world.obstacles_xyr_m if obstacles_xyr_m is None else obstacles_xyr_m,
            velocities,
            neighbours=self.neighbours,
        )
        self.deadlocks[k] = int(np.count_nonzero(safe.deadlock))
        self.fallbacks[k] = int(np.count_nonzero(safe.fallback))
        if len(safe.closest_m):
            i = int(np.argmin(safe.closest_m))
            closest = float(safe.closest_m[i])
            self.closest_m[k] = closest
            if math.isfinite(closest):
                dx, dy = poses[:, 0] - poses[i, 0], poses[:, 1] - poses[i, 1]
                gaps2 = dx * dx + dy * dy
                gaps2[i] = np.inf
                j = int(np.argmin(gaps2))
                self.pairs[k] = (i, j) if abs(math.hypot(dx[j], dy[j]) - closest) < 1e-9 else (i, -1)
        return safe.v_mps, safe.omega_radps


def _pose(t_s: float, state: VehicleState, n: int) -> Pose:
    return Pose(
        t=t_s,
        x=float(state.x_m[n]),
        y=float(state.y_m[n]),
        theta=float(state.theta_rad[n]),
        v=float(state.v_mps[n]),
        omega=float(state.omega_radps[n]),
    )
