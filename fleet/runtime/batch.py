"""A host's control step as arrays: every hosted robot's virtual leader and command in one pass.

Each robot keeps its own `Agent` for what is its own (its link: commands, mission, queries,
status, liveliness; the leader's mission; teleop). What a follower computes is batched: its
reference is built from its parent's virtual leader of the SAME period when the parent lives
in this host (the cascade: no period of delay inside a host), otherwise from the parent's
newest reference on the wire (extrapolated to now, as `ReferenceSource.choose` does); each
level's slots are one product with F, Ḟ, F̈, and the law C runs once over every robot that
drives. Whatever is unusual (no fresh parent, an "actual" level, no pose, not set off yet, no
fleet time) goes through the robot's own per-agent code, so results are the per-agent path's: a
period is the agent's own `begin`, `act` (or `hold`) and `end`, with the batched maths in between
for the robots that take it.
The links keep their references lazily: a payload is decoded only when a choice reads it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from fleet.config import FleetConfig
from fleet.contract.bridge import MeasuredPose
from fleet.contract.wire import Pose, Reference, ReferenceLike, RobotState
from fleet.contract.wire_rows import RowEncoder
from fleet.core.arrays import Array
from fleet.core.batch_tracking import extrapolated_poses, slots
from fleet.core.formation import Heading
from fleet.core.steering import at_rest, steer
from fleet.core.virtual_leader import Kinematics, UnicyclePose
from fleet.runtime.agent import Agent
from fleet.runtime.fleet_time import TimeCheck
from fleet.runtime.host_ears import HostEars
from fleet.runtime.references import Chosen, heading_of
from fleet.runtime.sim_fleet import SimFleet, SimVehicle

log = logging.getLogger("fleet.runtime.host")


@dataclass(slots=True)
class Step:
    """What one hosted robot did in the last period (for its children and the host's trace)."""

    chosen: Chosen | None = None  # its virtual leader when its own per-agent code chose it (or it held)
    heading: Heading | None = None  # the leader's heading it turned with, when it had a virtual leader
    source: int = -1  # the robot whose reference was used (-1: none, or the leader's own path)
    source_t: float = 0.0  # that reference's time
    source_rx: float = 0.0  # when it reached this process (the period's own time when computed here)
    command_s: float = 0.0  # when the command was issued


class BatchedStep:
    """One period of every hosted robot, generation by generation, with the followers' maths as arrays."""

    def __init__(
        self,
        config: FleetConfig,
        agents: Sequence[Agent],
        clock: Callable[[], float],
        sim: SimFleet | None = None,
        trace: bool = False,
        ears: HostEars | None = None,
    ) -> None:
        self.config = config
        self.trace = trace
        """Whether each command's time is read for the trace (a clock reading per robot otherwise saved)."""
        self.sim = sim
        """The host's sim vehicles, integrated together at the start of each period."""
        self.ears = ears
        """What the host heard for its robots, handed to their links at the start of each period."""
        self.agents = list(agents)
        self.clock = clock
        self.gains = config.gains.build()
        self.rest = config.rest.build()
        self.index = {agent.robot.number: k for k, agent in enumerate(self.agents)}
        depth = [len(agent.source.ancestors) for agent in self.agents]
        self.generations = [[k for k in range(len(self.agents)) if depth[k] == d] for d in sorted(set(depth))]
        self.batchable = [
            agent.follower is not None and agent.formation.level_of(agent.robot.number).reference == "virtual"
            for agent in self.agents
        ]
        self.levels = [agent.robot.label.level for agent in self.agents]
        self.offsets_m: Array = np.array([agent.formation.offsets_m[agent.robot.number] for agent in self.agents])
        self.now = 0.0
        """The time of the last period (every hosted robot's `now`)."""
        self.steps = [Step() for _ in self.agents]
        # Each hosted robot's virtual leader of this period: x, y, ẋ, ẏ, ẍ, ÿ, and its θ.
        self.rows = np.zeros((len(self.agents), 6))
        self.theta = np.zeros(len(self.agents))
        # The unicycle reference each batched robot tracks this period: x, y, θ, v, ω.
        self.references = np.zeros((len(self.agents), 5))
        self._pending_pose: dict[int, MeasuredPose | None] = {}
        self._headings: dict[int, Heading] = {}
        # Each robot's row in the sim fleet (-1: a bridge of its own): their poses are read and encoded at once.
        self.sim_rows = [
            a.bridge.row if isinstance(a.bridge, SimVehicle) and sim is not None and a.bridge.fleet is sim else -1
            for a in self.agents
        ]
        self._poses_wire = RowEncoder(Pose)
        self._references_wire = RowEncoder(Reference)
        self._sim_payloads: list[bytes] = []
        self._sim_poses: list[list[float]] = []
        self._heard: dict[int, tuple[ReferenceLike, tuple[Array, float, Heading, int, float, float]]] = {}
        """Per parent heard from the wire, this period's centre from its reference (the same for its children)."""

    def tick(self, missed: int, time_check: TimeCheck | None = None) -> None:
        """One period of every hosted robot, told of the `missed` periods before it and, with fleet
        time, whether the host's clock may be trusted (`time_check`, read once for all)."""
        if self.sim is not None:
            self.sim.advance()
            poses = self.sim.pose_rows()
            self._sim_payloads, self._sim_poses = self._poses_wire.encode(poses), poses.tolist()
        now = self.now = self.clock()
        self._heard.clear()
        if self.ears is not None and (time_check is None or time_check.ok):  # nothing is heard on an untrusted clock
            self.ears.drain(now)
        drive: list[tuple[int, MeasuredPose]] = []
        for generation in self.generations:
            wire: list[int] = []
            for k in generation:
                agent = self.agents[k]
                agent.counters.missed_periods += missed
                if time_check is not None:
                    agent.time_check = time_check
                self.steps[k] = Step()
                if not agent.time_check.ok:
                    agent.hold()
                    continue
                agent.begin(now)  # the period's start, as the agent's own `tick` has it
                pose = self._measure(k)
                if self.batchable[k]:
                    wire.append(k)
                    self._pending_pose[k] = pose
                else:
                    self._keep(k, agent.act(now, pose), now)
            drive.extend(self._choose(wire, now))
        self._drive(drive, now)
        for agent in self.agents:
            agent.end()

    def _measure(self, k: int) -> MeasuredPose | None:
        """Robot k's pose, published (`Control.measure`); a sim vehicle's from the payloads encoded at once."""
        row = self.sim_rows[k]
        if row < 0:
            return self.agents[k].control.measure()
        control = self.agents[k].control
        pose = MeasuredPose(*self._sim_poses[row])  # what `SimVehicle.latest_pose` reads, read for all at once
        payload = self._sim_payloads[row]
        control.link.put_pose(payload)
        if control.safety is not None:  # the same bytes under its spatial cell, for the neighbours' safety layers
            control.safety.share(payload, pose.x_m, pose.y_m)  # type: ignore[union-attr]
        return pose

    def _stamp(self) -> float:
        return self.clock() if self.trace else 0.0

    # ----- the references ---------------------------------------------------------------------
    def _keep(self, k: int, chosen: Chosen | None, now: float, write_rows: bool = True) -> None:
        """Remember robot k's virtual leader of this period, for its children in this host
        (`write_rows` False: its group has written them already)."""
        step = self.steps[k]
        step.chosen, step.command_s = chosen, self._stamp()
        step.heading = None if chosen is None else chosen.heading
        agent = self.agents[k]
        number = agent.reference_source
        if number is not None and number in agent.source.latest:
            step.source, step.source_t = number, float(agent.source.latest[number].t)
        if chosen is None or not write_rows:
            return
        point = chosen.point
        self.rows[k, 0:2] = point.position_m
        self.rows[k, 2:4] = point.velocity_mps
        self.rows[k, 4:6] = point.acceleration_mps2
        self.theta[k] = float(chosen.pose.theta_rad)

    def _centre(self, k: int, now: float) -> tuple[Array, float, Heading, int, float, float] | None:
        """Robot k's centre (its parent's virtual leader at now), θ, heading, source, its t and arrival;
        None when its parent has none this period (the per-agent choice then decides)."""
        agent = self.agents[k]
        parent = agent.source.parent
        if parent is None:
            return None
        j = self.index.get(parent)
        if j is not None and (heading := self.steps[j].heading) is not None:  # the cascade: this very period's
            return self.rows[j], float(self.theta[j]), heading, parent, now, now
        source = agent.source
        agent.link.take_reference(parent, now)
        reference = source.latest.get(parent)
        if reference is None or parent in source.departed or not source.fresh(reference.t, now):
            return None
        known = self._heard.get(parent)
        if known is not None and known[0] is reference:  # its siblings' parent's, decoded once (`ReferenceDecoder`)
            return known[1]
        dt = now - reference.t
        row = np.array([reference.x, reference.y, reference.vx, reference.vy, reference.ax, reference.ay])
        row[0:2] += row[2:4] * dt + 0.5 * row[4:6] * dt * dt
        row[2:4] += row[4:6] * dt
        centre = row, reference.theta, heading_of(reference, dt), parent, reference.t, 0.0
        self._heard[parent] = (reference, centre)
        return centre

    def _choose(self, ks: list[int], now: float) -> list[tuple[int, MeasuredPose]]:
        """The virtual leaders of one generation's followers, a level's group at a time."""
        groups: dict[tuple[int, object, Heading | None], list[tuple[int, Array, float, int, float, float]]] = {}
        drive: list[tuple[int, MeasuredPose]] = []
        for k in ks:
            agent = self.agents[k]
            pose = self._pending_pose.pop(k)
            centre = self._centre(k, now)
            if centre is None:  # no parent's reference: the nearest fresh ancestor, or hold (per agent)
                self._keep(k, agent.act(now, pose), now)
                continue
            row, theta, heading, source, source_t, source_rx = centre
            level = self.levels[k]
            turned = agent.formation.levels[level - 1].frame == "leader"
            commands = agent.formation.timelines[level - 1].commands
            key = (level, commands, heading if turned else None)
            groups.setdefault(key, []).append((k, row, theta, source, source_t, source_rx))
            self._headings[k] = heading
            self._pending_pose[k] = pose
        for (level, _, _), members in groups.items():
            rows = [m[0] for m in members]
            k0 = rows[0]
            formation = self.agents[k0].formation
            f, f_dot, f_ddot = formation.transform_at(level, now, self._headings[k0])
            centres = np.array([m[1] for m in members])
            thetas = np.array([m[2] for m in members])
            point, pose_ref = slots(centres, thetas, self.offsets_m[rows], f, f_dot, f_ddot)
            resting = at_rest(pose_ref)
            index = np.array(rows, dtype=np.intp)
            self.rows[index, 0:2], self.rows[index, 2:4] = point.position_m, point.velocity_mps
            self.rows[index, 4:6], self.theta[index] = point.acceleration_mps2, pose_ref.theta_rad
            self.references[index] = np.column_stack(
                (pose_ref.x_m, pose_ref.y_m, pose_ref.theta_rad, pose_ref.v_mps, pose_ref.omega_radps)
            )
            publishing: list[int] = []
            for n, (k, _, _, source, source_t, source_rx) in enumerate(members):
                drive_pose = self._one(k, n, point, pose_ref, bool(resting[n]), (source, source_t, source_rx), now)
                if drive_pose is not None:
                    drive.append((k, drive_pose))
                    publishing.append(n)
            if publishing:
                self._publish_references(now, [rows[n] for n in publishing])
        return drive

    def _publish_references(self, now: float, ks: list[int]) -> None:
        """The references of a group's driving robots `ks` that someone hears (`FleetLink.reference_heard`,
        or the host's batch is `watched`), encoded at once and put."""
        ks = [k for k in ks if (link := self.agents[k].link).reference_heard or link.watched]
        if not ks:
            return
        values = np.empty((len(ks), 13))
        values[:, 0] = now
        index = np.array(ks, dtype=np.intp)
        values[:, 1:7] = self.rows[index]
        values[:, 7:10] = self.references[index, 2:5]
        headings = [self.steps[k].heading for k in ks]
        values[:, 10:13] = [(h.theta_rad, h.omega_radps, h.domega_radps2) for h in headings]  # type: ignore[union-attr]
        for k, payload in zip(ks, self._references_wire.encode(values), strict=True):
            self.agents[k].link.put_reference(payload)

    def _one(
        self,
        k: int,
        n: int,
        point: Kinematics,
        pose_ref: UnicyclePose,
        resting: bool,
        origin: tuple[int, float, float],
        now: float,
    ) -> MeasuredPose | None:
        """Robot k's chosen reference (row n of a group): kept, and its pose if it drives (its reference is
        then published with its group's); one that holds goes through its own `Control.command`."""
        agent = self.agents[k]
        source, source_t, source_rx = origin
        heading = self._headings.pop(k)
        follower = agent.follower
        if follower is not None:
            if follower.number != source and follower.number is not None and source == agent.source.parent:
                log.info("reference from %s again", agent.config.hierarchy.robots[source].label)
            follower.number = source
        pose = self._pending_pose.pop(k)
        step = self.steps[k]
        step.heading, step.command_s = heading, self._stamp()
        step.source, step.source_t, step.source_rx = source, source_t, source_rx
        if pose is None or (agent.link.mission_t0 is None and resting):
            chosen = Chosen(
                Kinematics(point.position_m[n], point.velocity_mps[n], point.acceleration_mps2[n]),
                UnicyclePose(
                    pose_ref.x_m[n], pose_ref.y_m[n], pose_ref.theta_rad[n], pose_ref.v_mps[n], pose_ref.omega_radps[n]
                ),
                heading,
                source,
                now - source_t,
            )
            step.chosen = chosen
            agent.control.command(now, pose, chosen)  # holds still and says why, as one agent would
            step.command_s = self._stamp()
            return None
        return pose

    # ----- the commands ------------------------------------------------------------------------
    def _drive(self, drive: list[tuple[int, MeasuredPose]], now: float) -> None:
        """The law C over every robot that drives, then each one's safety filter, command and state."""
        if not drive:
            return
        ks = [k for k, _ in drive]
        poses = np.array([(p.t_s, p.x_m, p.y_m, p.theta_rad, p.v_mps, p.omega_radps) for _, p in drive])
        x, y, theta = extrapolated_poses(poses, now)
        rows = self.references[np.array(ks, dtype=np.intp)]
        reference = UnicyclePose(rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3], rows[:, 4])
        v, omega, error_m = steer(x, y, theta, reference, self.gains, self.rest)
        vs, omegas, errors = v.tolist(), omega.tolist(), error_m.tolist()  # plain floats, one call each
        for n, k in enumerate(ks):
            agent = self.agents[k]
            control = agent.control
            v_mps, omega_radps = vs[n], omegas[n]
            if control.safety is not None:
                v_mps, omega_radps = control.safety.filter(
                    now, float(x[n]), float(y[n]), float(theta[n]), v_mps, omega_radps
                )
            agent.bridge.send(v_mps, omega_radps)
            self.steps[k].command_s = self._stamp()
            control.last_error_m = errors[n]
            health = agent.bridge.health()
            state = RobotState.RUNNING if health.ok else RobotState.DEGRADED  # a follower's choice never pauses
            if state != control.state:
                log.info("%s: tracking its virtual leader", state)
            control.state, control.detail = state, "" if health.ok else health.detail
