"""The leader's mission: when the fleet sets off, its schedule, its pauses; and an external leader.

The leader waits (bounded by `start_timeout_s`) until every robot of the config is alive, then
sets off, announces the fleet's start on `mission` and carries out the config's schedule by
publishing each formation command SCHEDULE_LEAD_S before it starts, on the same keys an operator
would use. Its reference is its path at its own mission time, which only runs while it sees its
fleet: cut off from every robot (its router gone, say), the leader stops too, and carries on
from there when they return. Under `fleet launch` it keeps its place on its path on disk
(`MissionMemory`): restarted, it takes the fleet's t0 and carries on from that place, its pauses
and its own absence counted as paused, as its robots stood still meanwhile.

An external leader (`[leader] path = "external"`) is driven by someone else: its own measured
motion is the fleet's reference, and a driver's teleop is passed on to its vehicle.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from fleet.config import FleetConfig
from fleet.contract.bridge import MeasuredPose
from fleet.contract.kept import KEPT_DIR, Kept
from fleet.contract.wire import SCHEDULE_LEAD_S, FormationMsg, RobotState
from fleet.core.estimation import RateEstimator
from fleet.core.formation import Heading
from fleet.core.paths import LeaderState
from fleet.core.virtual_leader import UnicyclePose
from fleet.runtime.commands import to_message
from fleet.runtime.control import Control, extrapolated_pose
from fleet.runtime.link import FleetLink
from fleet.runtime.planning import LivePlanner
from fleet.runtime.references import Chosen

log = logging.getLogger(__name__)


def _chosen(state: LeaderState, paused: bool = False, blocked: str = "") -> Chosen:
    """The leader's reference: a state of its path (or of its own motion) as a virtual leader."""
    pose = UnicyclePose(
        *(np.asarray(v) for v in (state.x_m, state.y_m, state.theta_rad, state.v_mps, state.omega_radps))
    )
    return Chosen(
        state.kinematics(),
        pose,
        Heading(state.theta_rad, state.omega_radps, state.domega_radps2),
        paused=paused,
        blocked=blocked,
    )


class MissionMemory(Kept):
    """The leader's place on its path, on disk: the fleet's t0, mission time, path time and path rate."""

    SAVE_PERIOD_S = 0.1
    """A restarted leader resumes at most this far behind where its predecessor was (speed × 0.1 s)."""

    def __init__(self, path: Path) -> None:
        super().__init__(path, 4, self.SAVE_PERIOD_S)

    @staticmethod
    def path_for(fleet: str) -> Path:
        """out/mission-state/<fleet>.json, beside the vehicles' out/sim-state/."""
        return KEPT_DIR / "mission-state" / f"{fleet}.json"


class LeaderMission:
    """The leader's duties each period: set off when it may, publish the schedule when due. With
    `memory`, its place on its path is kept there and a restart carries on from it."""

    def __init__(self, config: FleetConfig, link: FleetLink, memory: MissionMemory | None = None) -> None:
        self.config = config
        self.link = link
        self.hierarchy = config.hierarchy
        self.path = config.leader.build()
        self.started_s = 0.0
        """When the leader came up (monotonic): it waits for its fleet at most `start_timeout_s` from then."""
        self.paused = False
        self._paused_since = 0.0
        self._paused_total_s = 0.0
        self._schedule: list[tuple[int, FormationMsg]] = []
        self.planner = LivePlanner(config, link, self.path) if config.planning else None
        self._mission_s = 0.0
        self._scheduled = False
        self.memory = memory
        self._resumed: tuple[float, float, float] | None = None
        """Restarted: where its predecessor was (mission time, path time, path rate)."""

    def declare(self) -> None:
        if self.planner is not None:
            self.planner.declare(self.link.session)

    def close(self) -> None:
        if self.planner is not None:
            self.planner.close()

    def tick(self, now: float) -> None:
        t0 = self.link.mission_t0
        if t0 is None:
            self._maybe_set_off(now)
        elif not self._scheduled:
            self._join(t0, now)
        self._publish_due_commands(now)
        if self.planner is not None and self.link.mission_t0 is not None:
            self._start_planner(self.link.mission_t0)
            self.planner.tick(now, self._mission_s)

    def _start_planner(self, t0: float) -> None:
        """The planner from the fleet's start on (and a restarted leader's path clock from its kept place)."""
        if self.planner is not None and self.planner.replanner is None:
            self.planner.set_off(t0, self._resumed)

    def _join(self, t0: float, now: float) -> None:
        """Restarted mid-run: the schedule from the fleet's t0, what has not ended; the path from the
        place its predecessor kept, if it kept one of this mission."""
        self._scheduled = True
        commands = self.config.schedule_commands(t0)
        self._schedule = [(level, to_message(c)) for level, c in commands if c.start_s + c.duration_s > now]
        log.info("the fleet set off at %.3f, before this leader started: carrying on its mission", t0)
        kept = self.memory.load() if self.memory is not None else None
        if kept is None or kept[0] != t0:
            log.warning("no place on the path kept for this mission: the path goes on from the fleet's t0")
            return
        _, mission_s, tau_s, rate = kept
        self._paused_total_s = max(0.0, now - t0 - mission_s)
        self._resumed = (mission_s, tau_s, rate)
        log.info(
            "carrying on the path from mission time %.2f s, where the last leader was (%.1f s paused in all)",
            mission_s,
            self._paused_total_s,
        )

    def _maybe_set_off(self, now: float) -> None:
        alive = self.link.liveliness.alive()
        missing = [str(r.label) for r in self.hierarchy.robots if r.label not in alive]
        waited = self.link.monotonic() - self.started_s
        if missing and waited < self.config.fleet.start_timeout_s:
            return
        if not self.link.mission_asked:  # a running mission may yet answer (a restart of this leader)
            return
        if str(self.link.label) in missing:  # its own token out of its own view: its session has no router
            self.link.warnings.warning(
                "own token", "not setting off: this robot's own token is not in sight (no router)", now
            )
            return
        if missing:
            log.warning("setting off after %.0f s without %s", waited, ", ".join(missing))
        self.link.announce_mission(now)
        self._scheduled = True
        self._schedule = [(level, to_message(c)) for level, c in self.config.schedule_commands(now)]
        log.info("fleet started at %.3f with %d robots", now, len(self.hierarchy) - len(missing))

    def _publish_due_commands(self, now: float) -> None:
        due = [(level, m) for level, m in self._schedule if m.start - SCHEDULE_LEAD_S <= now]
        for level, message in due:
            self.link.publish_command(level, message, now)
        self._schedule = [item for item in self._schedule if item not in due]

    def _fleet_in_sight(self) -> bool:
        """Whether the leader still sees any other robot alive (or leads no one)."""
        if len(self.hierarchy) == 1:
            return True
        return any(label != self.link.label for label in self.link.liveliness.alive())

    def choose(self, now_s: float, pose: MeasuredPose | None = None) -> Chosen | None:
        """The path at the leader's own mission time (0 until it sets off), held while paused; None until
        it knows whether its fleet is under way (a restarted leader's start would mislead its robots)."""
        path_time = 0.0
        t0 = self.link.mission_t0
        if t0 is None and not self.link.mission_asked:
            return None
        if t0 is not None and not self._scheduled:  # heard in this period's intake, before the tick
            self._join(t0, now_s)
            self._start_planner(t0)  # its clock now, not at the next tick: it may have slowed the path
        if t0 is not None:
            in_sight = self._fleet_in_sight()
            if not in_sight and not self.paused:
                log.warning("no robot of the fleet in sight; the leader stops")
                self._paused_since = now_s
            elif in_sight and self.paused:
                log.info("the fleet is back in sight; carrying on")
                self._paused_total_s += now_s - self._paused_since
            self.paused = not in_sight
            path_time = (self._paused_since if self.paused else now_s) - t0 - self._paused_total_s
        self._mission_s = path_time
        replanner = self.planner.replanner if self.planner is not None else None
        state = replanner.leader(path_time) if replanner is not None else self.path.at(path_time)
        if t0 is not None and self.memory is not None:
            tau_s, rate = (replanner.clock.tau(path_time), replanner.clock.rate_to) if replanner else (path_time, 1.0)
            self.memory.save(now_s, t0, path_time, tau_s, rate)
        if self.paused:
            state = LeaderState(state.x_m, state.y_m, state.theta_rad, 0.0, 0.0, 0.0, 0.0)
        return _chosen(state, self.paused, self.planner.blocked if self.planner is not None else "")


class ExternalLeader:
    """An external leader's reference: its own measured motion, with v̇ and ω̇ estimated."""

    def __init__(self, config: FleetConfig) -> None:
        self.stale_after_s = config.fleet.stale_after_s
        self._dv = RateEstimator()
        self._domega = RateEstimator()

    def choose(self, now_s: float, pose: MeasuredPose | None) -> Chosen | None:
        if pose is None or now_s - pose.t_s > self.stale_after_s:
            return None
        dv, domega = self._dv.update(pose.t_s, pose.v_mps), self._domega.update(pose.t_s, pose.omega_radps)
        x, y, theta = extrapolated_pose(pose, now_s)
        return _chosen(LeaderState(x, y, theta, pose.v_mps, pose.omega_radps, dv, domega))


class TeleopControl(Control):
    """An external leader's command: a fresh teleop passed on to its vehicle (a sim bridge; an
    observing MAVLink bridge ignores it), else a stop; its motion is published as the reference."""

    def command(self, now: float, pose: MeasuredPose | None, chosen: Chosen | None) -> None:
        teleop = self.link.teleop
        fresh = teleop is not None and -1.0 < now - teleop.t <= self.stale_after_s
        if fresh and teleop is not None:
            v_mps, omega_radps = teleop.v, teleop.omega
            if self.safety is not None and pose is not None:  # the one robot a human drives into the others
                x, y, theta = extrapolated_pose(pose, now)
                v_mps, omega_radps = self.safety.filter(now, x, y, theta, v_mps, omega_radps)
            self.bridge.send(v_mps, omega_radps)
        else:
            self.bridge.send(0.0, 0.0)
        if self.state != RobotState.EXTERNAL:
            log.info("external: the leader is driven by someone else; its motion is the fleet's reference")
        self.state, self.detail = RobotState.EXTERNAL, "" if fresh else "no driver"
        if chosen is not None:
            self.link.publish_reference(now, chosen)
