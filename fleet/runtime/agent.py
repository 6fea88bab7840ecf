"""One robot's agent: what a real robot runs on its own computer.

Every control period it reads its vehicle's pose through the bridge and publishes it, builds
its virtual leader from its reference robot's published virtual leader (extrapolated to now
by that message's timestamp) and its level's transform, tracks it with the law C, and
publishes its own virtual leader for the robots below. It holds a liveliness token while it
runs. A reference older than `stale_after_s` stops the robot until fresh data returns.

Every time it puts on the wire and every age it judges is fleet time (`clock`, a `FleetTime`
when given as `fleet_time`): a robot whose fleet time is unknown or looser than `[time]
max_uncertainty_s` holds still, publishes nothing but its status, and says `no-time`. Periods,
deadlines and timeouts run on `monotonic`.

The agent is three parts and the loop that ties them: its link to the fleet (`link.py`: zenoh,
what it hears and says), the leader's mission (`mission.py`: setting off, the schedule, pauses,
an external leader) and the control step (`control.py`: pose → chosen reference → command).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import zenoh

from fleet.config import FleetConfig
from fleet.contract.bridge import Bridge, Clock, MeasuredPose
from fleet.contract.keys import Keys
from fleet.contract.wire import MAX_TIME_S, MIN_TIME_S, RobotState, Status, Trace, encode
from fleet.core.hierarchy import Label
from fleet.runtime.commands import FormationBook
from fleet.runtime.control import Control, FollowerReference
from fleet.runtime.fleet_time import FleetTime, TimeCheck
from fleet.runtime.link import STATUS_PERIOD_S, Counters, FleetLink, LinkMode
from fleet.runtime.mission import ExternalLeader, LeaderMission, MissionMemory, TeleopControl
from fleet.runtime.pacing import Pacer
from fleet.runtime.references import Chooser, Chosen, ReferenceSource
from fleet.runtime.safety_layer import Neighbourhood, SafetyLayer
from fleet.runtime.watch_batch import WatchBatch

__all__ = ["STATUS_PERIOD_S", "Agent", "Counters", "LinkMode"]


class Agent:
    """The control loop of one robot; the session, bridge and clocks are given, so tests can drive it."""

    def __init__(
        self,
        config: FleetConfig,
        label: Label,
        session: zenoh.Session,
        bridge: Bridge,
        clock: Clock = time.time,
        monotonic: Clock = time.monotonic,
        fleet_time: FleetTime | None = None,
        neighbourhood: Neighbourhood | None = None,
        trace: bool = False,
        alone: bool = False,
        link_mode: LinkMode | None = None,
        restarts: int = 0,
        kept: bool = False,
        batch: WatchBatch | None = None,
    ) -> None:
        """`alone`: in a process of its own (`fleet agent`), a follower steps as soon as the reference it
        builds on arrives and hears the ancestors above its parent only while the parent ails
        (`LinkMode.agent`); `link_mode` instead: how a host's robot hears. `kept`: the leader keeps its
        place on its path on disk for a restart (`MissionMemory`). `batch`: its host's batch for watchers,
        shared by every hosted robot (None: its own)."""
        self.config = config
        self.restarts = restarts
        """How many times this robot's process was started again after failing (its status says it)."""
        self.fleet_time = fleet_time
        """Whether the robot may drive on its clock; None: the clock is trusted (tests, one machine)."""
        self.time_check = TimeCheck(fleet_time is None, 0.0, 0.0, "")
        self.monotonic = monotonic
        self.formation = config.formation()  # its own: the formation book changes its timelines
        self.robot = config.hierarchy.by_label(label)
        self.label = label
        self.bridge = bridge
        self.clock = clock
        self.counters = Counters()
        self.book = FormationBook(self.formation)
        # Followers: the ancestors' references and which one was used last.
        self.source = ReferenceSource(self.formation, self.robot.number, config.fleet.stale_after_s)
        if link_mode is None:
            link_mode = LinkMode.agent(follower=self.robot.reference is not None, alone=alone, trace=trace)
        # A follower's parent's references decoded as they come, the other ancestors' when the choice needs
        # them (`_decode_references`): most periods, one decode instead of one per ancestor.
        self.owns_batch = batch is None
        self.batch = WatchBatch(session, Keys(config.fleet.name), label) if batch is None else batch
        self.link = FleetLink(
            config, self.robot, session, self.book, self.source, self.counters, clock, monotonic, link_mode, self.batch
        )
        self.keys: Keys = self.link.keys
        self.is_leader = self.link.is_leader
        self.mission: LeaderMission | None = None
        if self.is_leader:
            memory = MissionMemory(MissionMemory.path_for(config.fleet.name)) if kept else None
            self.mission = LeaderMission(config, self.link, memory)
        self.follower: FollowerReference | None = None
        self.chooser: Chooser
        if self.link.external:
            self.chooser = ExternalLeader(config)
            self.control: Control = TeleopControl(config, bridge, self.link, self.source, self.counters)
        else:
            if self.mission is not None:
                self.chooser = self.mission
            else:
                self.chooser = self.follower = FollowerReference(self.source, config.hierarchy)
            self.control = Control(config, bridge, self.link, self.source, self.counters)
        # The safety layer (docs/safety.md), on its own neighbourhood unless a host shares one.
        self.owns_neighbourhood = neighbourhood is None
        self.neighbourhood = Neighbourhood(config, self.counters) if neighbourhood is None else neighbourhood
        if config.safety.on(config.robot):
            self.control.safety = SafetyLayer(config, self.robot.number, self.neighbourhood)
        self.trace = trace
        """Publish a Trace per step (bench/latency.py): when it began and commanded, and from what."""
        self._trace_pub: zenoh.Publisher | None = None
        self._step_s = 0.0

    # ----- what the agent is doing --------------------------------------------------------
    @property
    def state(self) -> RobotState:
        return self.control.state

    @property
    def detail(self) -> str:
        return self.control.detail

    @property
    def mission_t0(self) -> float | None:
        """When the leader set off, once this robot knows it."""
        return self.link.mission_t0

    @property
    def reference_source(self) -> int | None:
        """The robot whose virtual leader this one's was built on in the last period."""
        return None if self.follower is None else self.follower.number

    @property
    def status_phase_s(self) -> float:
        """Delay of this agent's status and sync times, so that many agents in one host spread them."""
        return self.link.status_phase_s

    def status(self) -> Status:
        """What the agent says about itself every STATUS_PERIOD_S, and once more when it stops."""
        now = self.clock()
        health = self.bridge.health()
        source = self.reference_source
        check = self.time_check
        return Status(
            t=now if check.ok else min(max(now, MIN_TIME_S), MAX_TIME_S),  # its own clock, however wrong
            state=self.state.value,
            detail=self.detail[:200],
            tracking_error_m=self.control.last_error_m,
            rejected=self.counters.rejected,
            bridge=health.state,
            armed=health.armed,
            mode=health.mode[:32],
            link_age_s=max(0.0, health.link_age_s),
            missed_periods=self.counters.missed_periods,
            periods=self.counters.periods,
            reference_from="" if source is None else str(self.config.hierarchy.robots[source].label),
            clock_offset_s=check.clock_offset_s,
            clock_uncertainty_s=check.uncertainty_s,
            safety_active=self.control.safety is not None and self.control.safety.active,
            closest_m=None if self.control.safety is None else self.control.safety.closest_m,
            restarts=self.restarts,
        )

    # ----- the loop -----------------------------------------------------------------------
    def declare(self) -> None:
        """Declare publishers, subscribers, queryables and, last, the liveliness token."""
        if self.control.safety is not None and self.owns_neighbourhood:
            self.neighbourhood.declare(self.link.session)
        if self.owns_batch:
            self.batch.declare()
        self.link.declare()
        if self.trace:
            self._trace_pub = self.link.session.declare_publisher(
                self.keys.trace(self.label), congestion_control=zenoh.CongestionControl.DROP
            )
        if self.mission is not None:
            self.mission.started_s = self.monotonic()
            self.mission.declare()

    # One period is `begin` (on trusted time), `act` on the vehicle's pose, and `end`; or `hold` then `end`
    # without fleet time. `tick` runs them for this robot; a vectorised host runs them for each of its robots
    # around its batched maths (batch.py).
    def begin(self, now: float) -> None:
        """The start of a period at `now`: the leader's duties, then everything that arrived."""
        if self.mission is not None:
            self.mission.tick(now)
        self.hear(now)

    def hear(self, now: float) -> None:
        """Take what arrived since the last period (`FleetLink.drain`)."""
        self._step_s = now
        self.link.drain(now)

    def act(self, now: float, pose: MeasuredPose | None) -> Chosen | None:
        """Choose the reference for `pose` and command the vehicle; the reference chosen (None: held)."""
        if self.follower is not None:
            self._decode_references(now)
        chosen = self.chooser.choose(now, pose)
        if self.follower is not None:  # the next arrival from the ancestor built on begins the next step
            self.link.wake_from(self.follower.number)
            self.link.watch_parent(chosen, now)  # the ancestors above the parent heard while it ails
        self.control.command(now, pose, chosen)
        if self._trace_pub is not None:
            self._publish_trace(self.clock())
        return chosen

    def hold(self) -> None:
        """A period without fleet time: nothing it hears can be judged, nothing it says stamped."""
        self.control.hold_without_time(self.time_check.detail)

    def end(self) -> None:
        """The end of a period: counted, and the status and syncs when due."""
        self.counters.periods += 1
        if self.owns_batch:
            self.batch.flush()
        self.link.after_period(self.status)

    def step(self, now: float | None = None) -> None:
        """One control step at `now` (the clock's reading if not given), without the leader's duties."""
        now = self.clock() if now is None else now
        self.hear(now)
        self.act(now, self.control.measure())

    def _decode_references(self, now: float) -> None:
        """Decode the references kept undecoded that the choice needs: when the parent cannot serve (none,
        departed or stale), every other ancestor's. The choice is the one made on all of them decoded (the
        nearest fresh ancestor), at one decode a period instead of one per ancestor. (A hosted agent may
        keep even its parent's undecoded: it is taken first.)"""
        link, source, parent = self.link, self.source, self.source.parent
        if parent is None:  # the leader: no ancestors
            return
        link.take_reference(parent, now)
        latest = source.latest.get(parent)
        if latest is None or parent in source.departed or not source.fresh(latest.t, now):
            link.take_references(now)

    def tick(self) -> None:
        """One control period: the leader's duties, the control step, status and sync when due."""
        now = None
        if self.fleet_time is not None:
            # Fleet time alone while it holds (a third of the check's cost); the whole check, wall clock and
            # all, for the status and when fleet time is unknown, too loose, or back after it was.
            if self.time_check.ok and not self.link.status_due():
                now = self.fleet_time.known_now()
            if now is None:
                self.time_check = self.fleet_time.check()
                now = self.time_check.fleet_time_s
            if self.clock is not self.fleet_time:  # a host's step clock: the reading is its own
                now = None
        if self.time_check.ok:
            now = self.clock() if now is None else now
            self.begin(now)
            self.act(now, self.control.measure())
        else:
            self.hold()
        self.end()

    def _publish_trace(self, command_s: float) -> None:
        src, src_t, src_rx = -1, 0.0, 0.0
        number = self.reference_source
        if number is not None and number in self.source.latest:
            src, src_t = int(number), float(self.source.latest[number].t)
            t, rx = self.link.arrival_s.get(number, (0.0, 0.0))
            src_rx = rx if t == src_t else 0.0
        trace = Trace(t=self._step_s, cmd=command_s, src=src, src_t=src_t, src_rx=src_rx)
        self._trace_pub.put(encode(trace))  # type: ignore[union-attr]

    def close(self) -> None:
        """Stop the vehicle, say so, and undeclare the liveliness token."""
        self.control.state = RobotState.STOPPED
        try:
            self.bridge.stop()
        finally:
            self.link.publish_status(self.status())
            if self.mission is not None:
                self.mission.close()
            self.link.close()
            if self.owns_batch:
                self.batch.close()
            if self.owns_neighbourhood:
                self.neighbourhood.close()

    def run(
        self, stop: threading.Event, duration_s: float | None = None, alive: Callable[[], None] | None = None
    ) -> None:
        """Run until `stop` is set (or for `duration_s`), then stop the vehicle and undeclare; `alive`
        is called after every period (systemd's watchdog, `sd_notify.Notifier.alive`).

        Built `alone`, a follower steps as soon as the reference it builds on arrives (the cascade: a command
        reaches level k in about k transports, not k periods); its period bounds the wait when none comes."""
        wake = self.link.arrived if self.link.mode.wake_on_reference else None
        self.declare()
        try:
            for missed in Pacer(self.config.period_s).periods(stop, duration_s, wake):
                self.counters.missed_periods += missed
                self.tick()
                if alive is not None:
                    alive()
        finally:
            self.close()
