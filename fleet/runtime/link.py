"""One robot's link to its fleet: every zenoh declaration an agent makes, and what it hears.

Each period the agent drains the link: formation commands and the fleet's start (`formation_sync.py`,
with the queries for them answered), its ancestors' references (`link_references.py`, from a
`ReferenceInbox`), the parent's pose for an "actual" level and a driver's teleop. A payload that does
not decode is counted as rejected and logged (rate limited). Who is alive comes from one
`LivelinessWatcher`. Status and syncs are paced by `status_pacing.py`. How the link hears is chosen
once, when it is built, by a `LinkMode`: an agent in its own process, a robot in a host, and so on.

A robot's own reference goes out only while someone subscribes to its key (`reference_heard`, from
zenoh's matching status): its children, an ancestor standing by for them, any other subscriber.
A robot without children, watched by nobody, skips encoding and putting it (half of what a leaf
publishes). Zenoh tells the link at once when the first subscriber comes (a matching listener), and
that subscriber hears the next period's reference. Poses, the fleet's output to the world, go out
always. While a watcher (a recorder, a viewer) subscribes to its process's batch (`watch_batch.py`),
both also go into the batch: the reference is then built even when nobody hears its own key, and
goes into the batch only.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import zenoh

from fleet.config import FleetConfig
from fleet.contract.bridge import Clock, MeasuredPose
from fleet.contract.keys import Keys
from fleet.contract.wire import (
    FormationMsg,
    Mission,
    Pose,
    Reference,
    ReferenceLike,
    Status,
    Teleop,
    WireError,
    decode,
    encode,
    encode_fields,
)
from fleet.core.hierarchy import Label, Robot
from fleet.runtime.authority import authority_for, commander_for
from fleet.runtime.commands import FormationBook
from fleet.runtime.formation_sync import (
    QUERY_TIMEOUT_S,
    REPLIES_PER_PERIOD,
    SYNC_DIGEST,
    FormationSync,
    Mailbox,
    News,
)
from fleet.runtime.link_references import STANDBY_HOLD_S, LinkReferences, standby_after_s
from fleet.runtime.liveliness import LivelinessWatcher
from fleet.runtime.matching import Heard
from fleet.runtime.pacing import Wake
from fleet.runtime.ratelimit import RateLimitedLog
from fleet.runtime.reference_inbox import REFERENCE_RING, ReferenceInbox
from fleet.runtime.references import Chosen, ReferenceSource
from fleet.runtime.status_pacing import STATUS_PERIOD_S, SYNC_MAX_PERIOD_S, SYNC_PERIOD_S, StatusPacing
from fleet.runtime.watch_batch import WatchBatch
from fleet.runtime.zenoh_session import robot_identity

__all__ = [
    "QUERY_TIMEOUT_S",
    "REFERENCE_RING",
    "REPLIES_PER_PERIOD",
    "STANDBY_HOLD_S",
    "STATUS_PERIOD_S",
    "SYNC_DIGEST",
    "SYNC_MAX_PERIOD_S",
    "SYNC_PERIOD_S",
    "Counters",
    "FleetLink",
    "LinkMode",
    "Mailbox",
    "News",
    "standby_after_s",
]

log = logging.getLogger(__name__)

Samples = zenoh.Subscriber[zenoh.handlers.Handler[zenoh.Sample]]


@dataclass(frozen=True)
class LinkMode:
    """How a link hears, fixed when it is built."""

    hears: bool = True
    """Declare and drain its own subscribers for formation commands, the mission, liveliness and its
    ancestors' references (False: a vectorised host hears each key once for all its robots and hands
    each link what it heard, `hear_*`)."""
    syncs: bool = True
    """Declare the formation queryable and ask for the formation (in a host, one robot does for all)."""
    wake_on_reference: bool = False
    """The ancestor built on comes by callback and sets `wake`, so the loop steps at once (the cascade)."""
    stand_by_on_demand: bool = False
    """The ancestors above the parent are heard only while the parent ails (`watch_parent`)."""
    lazy_references: bool = False
    """Each ancestor's newest reference waits undecoded until a step needs it."""
    eager_parent: bool = False
    """With lazy references, the parent's are still decoded as they come (every payload of the one built
    on is judged, a bad one counted; the others wait)."""
    stamp_arrivals: bool = False
    """Stamp each reference's arrival, kept in `arrival_s` (the trace)."""
    status_phase_s: float = 0.0
    """Delay of the status and sync times, so that many agents in one host spread them."""
    wake: Wake | None = None
    """The wake the references set (a host's, shared by its robots); None: the link's own."""
    decoder: Callable[[bytes], ReferenceLike] | None = None
    """How a reference is decoded (None: `decode_reference`); a host decodes each payload once for all."""

    @classmethod
    def agent(cls, follower: bool, alone: bool, trace: bool = False) -> LinkMode:
        """One robot's agent: a follower keeps its ancestors' references lazily but its parent's; `alone` (a
        process of its own) it steps on its parent's arrivals and hears the others only while it ails."""
        waits = follower and alone
        return cls(
            wake_on_reference=waits,
            stand_by_on_demand=waits,
            lazy_references=follower,
            eager_parent=follower,
            stamp_arrivals=trace,
        )


@dataclass
class Counters:
    """What an agent counts over its life (its status carries `rejected` and `missed_periods`)."""

    periods: int = 0
    missed_periods: int = 0
    rejected: int = 0
    stale_periods: int = 0


class FleetLink:
    """The declarations of one robot on `session`, and the draining of what they receive."""

    def __init__(
        self,
        config: FleetConfig,
        robot: Robot,
        session: zenoh.Session,
        book: FormationBook,
        source: ReferenceSource,
        counters: Counters,
        clock: Clock,
        monotonic: Clock = time.monotonic,
        mode: LinkMode | None = None,
        batch: WatchBatch | None = None,
    ) -> None:
        """`batch`: where this robot's pose and reference also go for watchers (its process's batch,
        `watch_batch.py`), declared and flushed by the agent or host that owns it."""
        self.keys = Keys(config.fleet.name)
        self.hierarchy = config.hierarchy
        self.robot, self.label = robot, robot.label
        self.session = session
        self.book = book
        if book.authority is None:  # with [security] on, only commands signed by the commander key count
            book.authority = authority_for(config)
        self.source = source
        self.counters = counters
        self.clock, self.monotonic = clock, monotonic
        self.mode = mode = LinkMode() if mode is None else mode
        self.is_leader = robot.reference is None
        self.commander = commander_for(config, robot_identity(robot.label)) if self.is_leader else None
        self.external = self.is_leader and config.leader.path == "external"
        self.warnings = RateLimitedLog(log)
        self.teleop: Teleop | None = None
        """The newest teleop heard (an external leader only)."""
        self.arrived = Wake() if mode.wake is None else mode.wake
        """Set when the reference built on arrives (`wake_on_reference`)."""
        inbox = None
        if mode.hears and not self.is_leader:
            inbox = ReferenceInbox(session, self.keys, self.hierarchy, self.arrived, monotonic, mode.stamp_arrivals)
        self.references = LinkReferences(
            source,
            self.hierarchy,
            inbox,
            self._reject,
            mode.lazy_references,
            mode.eager_parent,
            mode.stand_by_on_demand,
            standby_after_s(config.period_s, config.fleet.stale_after_s),
            mode.decoder,
        )
        self.sync = FormationSync(session, self.keys, book, self.is_leader, monotonic, self._reject)
        self.pacing = StatusPacing(mode.status_phase_s)
        self._reference_heard: Heard | None = None
        self.batch = batch
        self._label_key = self.label.key()
        self._parent_pose_sub: Samples | None = None
        self._teleop_sub: Samples | None = None
        self._ever_alive: set[int] = set()
        self._last_now = 0.0

    # ----- what the parts hold ------------------------------------------------------------
    @property
    def mission_t0(self) -> float | None:
        """When the leader set off: announced by the leader itself, heard by everyone else."""
        return self.sync.mission_t0

    @property
    def mission_asked(self) -> bool:
        """The leader: whether the fleet has answered its question for a running mission (every reply in
        and taken): only then may it set off, so that a leader restarted mid-run keeps the fleet's t0."""
        return self.sync.mission_asked

    @property
    def status_phase_s(self) -> float:
        return self.pacing.phase_s

    @property
    def standby_after_s(self) -> float:
        return self.references.standby_after_s

    @property
    def standing_by(self) -> list[int]:
        """The ancestors above the parent that this link hears now."""
        return self.references.standing_by

    @property
    def arrival_s(self) -> dict[int, tuple[float, float]]:
        """Per ancestor, the `t` of its newest reference taken and when it arrived (the trace)."""
        return self.references.arrival_s

    @property
    def waiting_references(self) -> list[int]:
        """The ancestors whose newest reference waits undecoded (lazy references)."""
        return self.references.waiting

    def serve_books(self, links: Sequence[FleetLink]) -> None:
        """What this link's formation sync learns goes into each of `links`' books too (a host's first robot
        syncs for all of them); before `declare()`."""
        self.sync.books = [link.book for link in links]

    # ----- set-up -------------------------------------------------------------------------
    def declare(self) -> None:
        """Declare publishers, subscribers, queryables, ask for what was missed and, last, the token."""
        s, k, mode = self.session, self.keys, self.mode
        drop = zenoh.CongestionControl.DROP
        # Express (each sample sent alone, no batching) only for a robot that others build on: its
        # children's cascade waits for each reference. A leaf's pose and reference go to watchers only
        # (a recorder, a viewer), and batched they cost the robot and the router a tenth of the CPU a
        # sample (docs/benchmarks.md, "Watching"): at 1000 robots, the difference between a watched
        # fleet that fits the machine and one that does not.
        express = bool(self.hierarchy.children(self.robot.number))
        self._pose_pub = s.declare_publisher(k.pose(self.label), congestion_control=drop, express=express)
        self._reference_pub = s.declare_publisher(k.reference(self.label), congestion_control=drop, express=express)
        self._reference_heard = Heard(self._reference_pub)
        self._status_pub = s.declare_publisher(k.status(self.label), congestion_control=drop)
        self.sync.declare(mode.hears, mode.syncs)
        if mode.hears:
            self.liveliness = LivelinessWatcher(s, k)
        if self.external:
            self._teleop_sub = s.declare_subscriber(k.teleop(self.label), zenoh.handlers.RingChannel(4))
        if not self.is_leader:
            self.references.declare()
            self.references.wake_from(None, self._last_now, mode.wake_on_reference)
            if self.book.formation.level_of(self.robot.number).reference == "actual":
                parent = self.hierarchy.robots[self.source.parent]  # type: ignore[index]
                self._parent_pose_sub = s.declare_subscriber(k.pose(parent.label), zenoh.handlers.RingChannel(4))
        if mode.syncs:
            self._sync_formation()
        if not self.is_leader and mode.hears:  # a host asks once for all its robots
            self.sync.ask_mission()
        if self.is_leader:  # restarted mid-run, it learns the running mission rather than start another
            self.sync.ask_mission()
        # Last, so that whoever sees this robot alive can also reach its subscribers.
        self._token = s.liveliness().declare_token(k.alive(self.label))
        self.pacing.start(self.monotonic())

    def close(self) -> None:
        """Undeclare the liveliness token: the fleet sees this robot leave at once."""
        self._token.undeclare()
        if self._reference_heard is not None:
            self._reference_heard.close()

    @property
    def reference_heard(self) -> bool:
        """Whether anyone subscribes to this robot's reference (zenoh's matching status); while nobody does,
        `publish_reference` puts none (and a host encodes and puts no reference for it). True until zenoh
        has said otherwise."""
        return self._reference_heard is None or self._reference_heard.heard

    @property
    def watched(self) -> bool:
        """Whether a watcher subscribes to this robot's process's batch (its reference is then built for it)."""
        return self.batch is not None and self.batch.heard

    def wake_from(self, number: int | None) -> None:
        """Let arrivals from ancestor `number` (None: the parent) wake the loop, and no other's."""
        self.references.wake_from(number, self._last_now, self.mode.wake_on_reference)

    def watch_parent(self, chosen: Chosen | None, now: float) -> None:
        """After a step: hear the ancestors above the parent while it ails (`stand_by_on_demand`)."""
        self.references.watch_parent(chosen, now)

    def _sync_formation(self) -> None:
        if self.sync.sync():  # the book changed since the last sync: the interval starts again
            self.pacing.restart()

    # ----- what goes out ------------------------------------------------------------------
    def publish_pose(self, pose: MeasuredPose) -> bytes:
        """Publish the vehicle's pose; returns the payload put (the safety layer sends it on under its cell)."""
        payload = encode_fields(Pose, (pose.t_s, pose.x_m, pose.y_m, pose.theta_rad, pose.v_mps, pose.omega_radps))
        self.put_pose(payload)
        return payload

    def publish_reference(self, now: float, chosen: Chosen) -> None:
        """Put the reference, if anyone hears it on its key or in the batch (`reference_heard`, `watched`)."""
        if self.reference_heard or self.watched:
            self.put_reference(encode_fields(Reference, chosen.reference_values(now)))  # reference_message's bytes

    def put_pose(self, payload: bytes) -> None:
        """Put a pose encoded already (a vectorised host encodes all its robots' at once), and into the
        batch while it is watched."""
        self._pose_pub.put(payload)
        batch = self.batch
        if batch is not None and batch.heard:
            batch.poses[self._label_key] = payload

    def put_reference(self, payload: bytes) -> None:
        """Put a reference encoded already, on its key while heard there and into the batch while it is
        watched: a vectorised host encodes at once those of its robots for whom either holds."""
        if self.reference_heard:
            self._reference_pub.put(payload)
        batch = self.batch
        if batch is not None and batch.heard:
            batch.references[self._label_key] = payload

    def publish_status(self, status: Status) -> None:
        self._status_pub.put(encode(status))

    def announce_mission(self, t0: float) -> None:
        """The leader's start: kept, published, and from now on the answer to mission queries."""
        self.sync.mission_t0 = t0
        # a command, not a stream: a router whose queue to a busy subscriber is full waits, not drops
        self.session.put(self.keys.mission, encode(Mission(t0=t0)), congestion_control=zenoh.CongestionControl.BLOCK)

    def publish_command(self, level: int, message: FormationMsg, now: float) -> None:
        """Publish a formation command as an operator would, and take it into this robot's own book."""
        key = self.keys.formation(level)
        if self.commander is not None:
            message = self.commander.sign(level, message)
        self.session.put(key, encode(message), congestion_control=zenoh.CongestionControl.BLOCK)
        self.sync.accept_formation(key, encode(message), now)

    def status_due(self) -> bool:
        """Whether `after_period` will publish the status at the end of this period."""
        return self.pacing.status_due(self.monotonic())

    def after_period(self, status: Callable[[], Status]) -> None:
        """Publish `status()` and ask again for commands (and the mission) when each is due."""
        tick = self.monotonic()
        if self.pacing.status_due(tick):
            if self.references.waiting:  # lazily kept references are checked at least this often
                self.references.take_all(self._last_now)
            self.publish_status(status())
            if self._reference_heard is not None:
                self._reference_heard.read()
            self.pacing.status_said(tick)
        if self.pacing.sync_due(tick):
            if self.mode.syncs:
                self._sync_formation()
            if self.sync.mission_t0 is None and not self.is_leader and self.mode.hears:
                self.sync.ask_mission()
            self.pacing.synced(tick)

    def sync_soon(self) -> None:
        """Ask for the formation again SYNC_PERIOD_S from now (or sooner): something changed, so something
        may have been missed."""
        self.pacing.sync_soon(self.monotonic())

    # ----- what comes in ------------------------------------------------------------------
    def drain(self, now: float) -> None:
        """Take everything that arrived since the last period, and answer the queries waiting."""
        hears = self.mode.hears
        if not (hears or self.is_leader or self.mode.syncs or self._parent_pose_sub or self.sync.replies_pending):
            self._last_now = now  # a hosted robot with nothing of its own to take: its host hears for it
            return
        self.sync.drain(now)  # commands, the mission, queries: only in a period when one came
        self._last_now = now
        self.references.drain(now)
        while self._parent_pose_sub is not None and (sample := self._parent_pose_sub.try_recv()) is not None:
            try:
                if not self.source.offer_parent_pose(decode(Pose, sample.payload.to_bytes()), now):
                    raise WireError("timestamp in the future")
            except WireError as error:
                self._reject("parent pose", error, now)
        while self._teleop_sub is not None and (sample := self._teleop_sub.try_recv()) is not None:
            try:
                self.teleop = decode(Teleop, sample.payload.to_bytes())
            except WireError as error:
                self._reject("teleop", error, now)
        alive = self.liveliness.take_change() if hears else None
        if alive is not None:
            self._update_departed(alive)
            self.sync_soon()
        self.sync.drain_replies(now)

    def take_reference(self, ancestor: int, now: float) -> None:
        """Decode and offer the newest reference of `ancestor` kept lazily, if one waits."""
        self.references.take(ancestor, now)

    def take_references(self, now: float) -> None:
        """Decode and offer every reference kept lazily (before a choice among all the ancestors)."""
        self.references.take_all(now)

    def _reject(self, what: str, error: Exception, now: float) -> None:
        self.counters.rejected += 1
        self.warnings.warning(what, f"rejected {what}: {error}", now)

    # ----- what a host heard for this robot (hears = False) -------------------------------
    def hear_formation(self, key: str, payload: bytes, now: float) -> None:
        """A formation command heard by the host: into the books this link serves (a rejection counted here)."""
        self.sync.accept_formation(key, payload, now, self.sync.books)

    def hear_mission(self, payload: bytes, now: float) -> None:
        """The fleet's start heard by the host (the leader's own clock is not restarted by it, unless it has
        none yet: a leader restarted mid-run learns the running mission)."""
        if not self.is_leader or self.mission_t0 is None:
            self.sync.accept_mission(payload, now)

    def hear_alive(self, alive: frozenset[Label]) -> None:
        """Liveliness changed, as the host's watcher saw it: who among this robot's ancestors left."""
        self._update_departed(alive)
        self.sync_soon()

    def hear_reference(self, ancestor: int, payload: bytes, now: float) -> None:
        """A reference of `ancestor` heard by the host, kept as one this link heard itself would be."""
        self.references.keep(ancestor, payload, now, 0.0)

    def _update_departed(self, alive: frozenset[Label]) -> None:
        """Liveliness changed: a SIGKILLed robot is seen leaving in milliseconds, a frozen one after
        about the lease. Only a robot seen alive can leave; one never seen has no fresh reference."""
        robots = self.hierarchy.robots
        present = {a for a in self.source.ancestors if robots[a].label in alive}
        self._ever_alive |= present
        departed = self._ever_alive - present
        for number in departed - self.source.departed:
            log.warning("robot %s left the fleet", robots[number].label)
        for number in self.source.departed - departed:
            log.info("robot %s is back", robots[number].label)
        self.source.departed = departed
