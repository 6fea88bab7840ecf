"""One robot's agent: what a real robot runs on its own computer.

Every control period it reads its vehicle's pose through the bridge and publishes it, builds
its virtual leader from its reference robot's published virtual leader (extrapolated to now
by that message's timestamp) and its level's transform, tracks it with the law C, and
publishes its own virtual leader for the robots below. It holds a liveliness token while it
runs. A reference older than `stale_after_s` stops the robot until fresh data returns.

The leader's virtual leader is its path. It waits (bounded) until every robot of the config is
alive, then sets off, announces the fleet's start on `mission` and carries out the config's
schedule by publishing formation commands on the same keys an operator would use.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

from fleet.config import FleetConfig
from fleet.contract.bridge import Bridge, MeasuredPose
from fleet.contract.keys import Keys
from fleet.contract.wire import (
    SCHEDULE_LEAD_S,
    FormationMsg,
    Mission,
    Pose,
    Reference,
    Status,
    Teleop,
    WireError,
    decode,
    encode,
    reference_message,
)
from fleet.core.estimation import RateEstimator
from fleet.core.formation import Heading
from fleet.core.hierarchy import Label
from fleet.core.paths import LeaderState
from fleet.core.steering import at_rest, steer
from fleet.core.unicycle import arc
from fleet.core.virtual_leader import Kinematics, UnicyclePose
from fleet.ops.process import RateLimitedLog
from fleet.runtime.commands import CommandRejected, FormationBook, to_message
from fleet.runtime.pacing import Pacer
from fleet.runtime.references import ReferenceSource
from fleet.runtime.zenoh_session import Replies, get_all

log = logging.getLogger("fleet.runtime.agent")

STATUS_PERIOD_S = 0.5
SYNC_PERIOD_S = 3.0
QUERY_TIMEOUT_S = 1.0
MAX_POSE_EXTRAPOLATION_S = 0.5


def extrapolated_pose(pose: MeasuredPose, now_s: float) -> tuple[float, float, float]:
    """The measured pose carried to now along its own arc (measurements arrive a little late)."""
    dt = min(max(now_s - pose.t_s, 0.0), MAX_POSE_EXTRAPOLATION_S)
    if dt < 1e-4:  # under 0.1 mm at the speeds of a ground robot
        return pose.x_m, pose.y_m, pose.theta_rad
    x, y, theta = arc(
        np.array([pose.x_m]),
        np.array([pose.y_m]),
        np.array([pose.theta_rad]),
        np.array([pose.v_mps]),
        np.array([pose.omega_radps]),
        dt,
    )
    return float(x[0]), float(y[0]), float(theta[0])


@dataclass
class Counters:
    periods: int = 0
    missed_periods: int = 0
    rejected: int = 0
    stale_periods: int = 0


class Agent:
    """The control loop of one robot; the session and bridge are given, so tests can drive it."""

    def __init__(
        self,
        config: FleetConfig,
        label: Label,
        session: zenoh.Session,
        bridge: Bridge,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.config = config
        self.formation = config.formation()
        self.robot = self.formation.hierarchy.by_label(label)
        self.label = label
        self.session = session
        self.bridge = bridge
        self.clock = clock
        self.keys = Keys(config.fleet.name)
        self.book = FormationBook(self.formation)
        self.counters = Counters()
        self.warnings = RateLimitedLog(log)
        self.is_leader = self.robot.reference is None
        self.path = config.leader.build()
        self.gains = config.gains.build()
        self.rest = config.rest.build()
        self.state = "starting"
        self.detail = ""
        # The mission: when the leader set off, and (the leader's own) time spent paused.
        self.mission_t0: float | None = None
        self._schedule: list[tuple[int, FormationMsg]] = []
        self._paused = False
        self._paused_since = 0.0
        self._paused_total_s = 0.0
        # An external leader: its own motion is the reference, driven by teleop on a sim bridge.
        self.external = self.is_leader and config.leader.path == "external"
        self._dv = RateEstimator()
        self._domega = RateEstimator()
        self._teleop: Teleop | None = None
        self.teleop_sub: zenoh.Subscriber[zenoh.handlers.Handler[zenoh.Sample]] | None = None
        # Followers: the ancestors' references and which one was used last.
        self.source = ReferenceSource(self.formation, self.robot.number, config.fleet.stale_after_s)
        self._reference_subs: dict[int, zenoh.Subscriber[zenoh.handlers.Handler[zenoh.Sample]]] = {}
        self.parent_pose_sub: zenoh.Subscriber[zenoh.handlers.Handler[zenoh.Sample]] | None = None
        self._source_number: int | None = None
        self._last_error_m = 0.0
        # Liveliness of the fleet, written by zenoh's callback thread.
        self._alive: set[str] = set()
        self._alive_lock = threading.Lock()
        self._alive_changed = False
        self._ever_alive: set[int] = set()
        self._pending_replies: list[tuple[float, Replies]] = []
        # The loop's timing (see `declare` and `tick`).
        self.status_phase_s = 0.0
        """Delay of this agent's status and sync times, so that many agents in one host spread them."""
        self._started_wall = 0.0
        self._next_status = 0.0
        self._next_sync = 0.0

    # ----- set-up -------------------------------------------------------------------------
    def _declare(self) -> None:
        s, k = self.session, self.keys
        drop = zenoh.CongestionControl.DROP
        self.pose_pub = s.declare_publisher(k.pose(self.label), congestion_control=drop, express=True)
        self.reference_pub = s.declare_publisher(k.reference(self.label), congestion_control=drop, express=True)
        self.status_pub = s.declare_publisher(k.status(self.label), congestion_control=drop)
        self.formation_sub = s.declare_subscriber(f"{k.prefix}/formation/*", zenoh.handlers.FifoChannel(256))
        # Queries wait in rings: a full FifoChannel would block whoever delivers, which can be
        # this loop itself in a host (see `Replies`); a dropped query ends unanswered by this
        # robot, and the asker has every other robot's answer and asks again.
        self.formation_queryable = s.declare_queryable(f"{k.prefix}/formation/*", zenoh.handlers.RingChannel(64))
        self.alive_sub = s.liveliness().declare_subscriber(f"{k.prefix}/alive/**", self._on_alive, history=True)
        if self.is_leader:
            self.mission_queryable = s.declare_queryable(k.mission, zenoh.handlers.RingChannel(64))
            if self.external:
                self.teleop_sub = s.declare_subscriber(k.teleop(self.label), zenoh.handlers.RingChannel(4))
        else:
            self.mission_sub = s.declare_subscriber(k.mission, zenoh.handlers.RingChannel(4))
            robots = self.formation.hierarchy.robots
            for ancestor in self.source.ancestors:  # nearest first; any of them can stand in
                self._reference_subs[ancestor] = s.declare_subscriber(
                    k.reference(robots[ancestor].label), zenoh.handlers.RingChannel(4)
                )
            if self.formation.level_of(self.robot.number).reference == "actual":
                parent = robots[self.source.parent]  # type: ignore[index]
                self.parent_pose_sub = s.declare_subscriber(k.pose(parent.label), zenoh.handlers.RingChannel(4))
        self._query_formation()
        if not self.is_leader:
            self._query_mission()
        # Last, so that whoever sees this robot alive can also reach its subscribers.
        self.token = s.liveliness().declare_token(k.alive(self.label))

    def _query_mission(self) -> None:
        replies = get_all(self.session, self.keys.mission, QUERY_TIMEOUT_S)
        self._pending_replies.append((self.clock() + QUERY_TIMEOUT_S, replies))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        """Liveliness (a zenoh callback thread): a SIGKILLed robot is seen leaving in milliseconds,
        a frozen one after about the lease."""
        key = str(sample.key_expr)
        with self._alive_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(key)
            else:
                self._alive.discard(key)
            self._alive_changed = True

    def _update_departed(self) -> None:
        with self._alive_lock:
            alive, self._alive_changed = set(self._alive), False
        robots = self.formation.hierarchy.robots
        present = {a for a in self.source.ancestors if self.keys.alive(robots[a].label) in alive}
        self._ever_alive |= present
        # Only a robot seen alive can leave; one never seen has no fresh reference anyway.
        departed = self._ever_alive - present
        for number in departed - self.source.departed:
            log.warning("robot %s left the fleet", robots[number].label)
        for number in self.source.departed - departed:
            log.info("robot %s is back", robots[number].label)
        self.source.departed = departed

    def _query_formation(self) -> None:
        replies = get_all(self.session, f"{self.keys.prefix}/formation/*", QUERY_TIMEOUT_S)
        self._pending_replies.append((self.clock() + QUERY_TIMEOUT_S, replies))

    # ----- inputs -------------------------------------------------------------------------
    def _reject(self, what: str, error: Exception, now: float) -> None:
        self.counters.rejected += 1
        self.warnings.warning(what, f"rejected {what}: {error}", now)

    def _accept_formation(self, key: str, payload: bytes, now: float) -> None:
        try:
            level = int(key.rsplit("/", 1)[1])
            message = decode(FormationMsg, payload)
            if self.book.accept(level, message):
                log.info(
                    "formation level %d -> phi=%.3f alpha=%.3f beta=%.3f gamma=%.3f from %+.2f s over %.2f s",
                    level,
                    message.phi,
                    message.alpha,
                    message.beta,
                    message.gamma,
                    message.start - now,
                    message.duration,
                )
        except (WireError, CommandRejected, ValueError) as error:
            self._reject(f"formation command on {key}", error, now)

    def _accept_mission(self, payload: bytes, now: float) -> None:
        try:
            mission = decode(Mission, payload)
        except WireError as error:
            self._reject("mission", error, now)
            return
        if self.mission_t0 != mission.t0:
            self.mission_t0 = mission.t0
            log.info("fleet started at %.3f", mission.t0)

    def _drain(self, now: float) -> None:
        while (sample := self.formation_sub.try_recv()) is not None:
            self._accept_formation(str(sample.key_expr), sample.payload.to_bytes(), now)
        if not self.is_leader:  # the leader owns the mission; nobody else may restart its clock
            while (sample := self.mission_sub.try_recv()) is not None:
                self._accept_mission(sample.payload.to_bytes(), now)
        while (query := self.formation_queryable.try_recv()) is not None:
            with query:
                for level in range(1, len(self.formation.levels) + 1):
                    key = self.keys.formation(level)
                    if query.key_expr.intersects(key):
                        for message in self.book.history(level):
                            query.reply(key, encode(message))
        if self.is_leader:
            while (query := self.mission_queryable.try_recv()) is not None:
                with query:
                    if self.mission_t0 is not None:
                        query.reply(self.keys.mission, encode(Mission(t0=self.mission_t0)))
        for ancestor, subscriber in self._reference_subs.items():
            while (sample := subscriber.try_recv()) is not None:
                try:
                    if not self.source.offer(ancestor, decode(Reference, sample.payload.to_bytes()), now):
                        raise WireError("timestamp in the future")
                except WireError as error:
                    self._reject("reference", error, now)
        while self.parent_pose_sub is not None and (sample := self.parent_pose_sub.try_recv()) is not None:
            try:
                if not self.source.offer_parent_pose(decode(Pose, sample.payload.to_bytes()), now):
                    raise WireError("timestamp in the future")
            except WireError as error:
                self._reject("parent pose", error, now)
        while self.teleop_sub is not None and (sample := self.teleop_sub.try_recv()) is not None:
            try:
                self._teleop = decode(Teleop, sample.payload.to_bytes())
            except WireError as error:
                self._reject("teleop", error, now)
        if self._alive_changed:
            self._update_departed()
        self._pending_replies = [
            (deadline, replies)
            for deadline, replies in self._pending_replies
            if self._drain_replies(replies, now) and now < deadline
        ]

    def _drain_replies(self, replies: Replies, now: float) -> bool:
        """Take the replies that have arrived; False once the query is complete."""
        complete = replies.complete  # read first: replies that land meanwhile are taken next time
        for reply in replies.take():
            if reply.ok is None:
                continue
            key = str(reply.ok.key_expr)
            if key == self.keys.mission:
                self._accept_mission(reply.ok.payload.to_bytes(), now)
            else:
                self._accept_formation(key, reply.ok.payload.to_bytes(), now)
        return not complete

    # ----- the leader's mission -----------------------------------------------------------
    def _missing_robots(self) -> list[str]:
        with self._alive_lock:
            alive = set(self._alive)
        return [str(r.label) for r in self.formation.hierarchy.robots if self.keys.alive(r.label) not in alive]

    def _maybe_set_off(self, now: float, started_s: float) -> None:
        missing = self._missing_robots()
        waited = now - started_s
        if missing and waited < self.config.fleet.start_timeout_s:
            self.detail = f"waiting for {len(missing)} robots"
            return
        if missing:
            log.warning("setting off after %.0f s without %s", waited, ", ".join(missing))
        self.mission_t0 = now
        self.session.put(self.keys.mission, encode(Mission(t0=now)))
        self._schedule = [(level, to_message(c)) for level, c in self.config.schedule_commands(now)]
        log.info("fleet started at %.3f with %d robots", now, len(self.formation.hierarchy) - len(missing))

    def _publish_due_commands(self, now: float) -> None:
        due = [(level, m) for level, m in self._schedule if m.start - SCHEDULE_LEAD_S <= now]
        for level, message in due:
            self.session.put(
                self.keys.formation(level),
                encode(message),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            self._accept_formation(self.keys.formation(level), encode(message), now)
        self._schedule = [item for item in self._schedule if item not in due]

    def _fleet_in_sight(self) -> bool:
        """Whether the leader still sees any other robot alive (or leads no one)."""
        if len(self.formation.hierarchy) == 1:
            return True
        with self._alive_lock:
            return any(key != self.keys.alive(self.label) for key in self._alive)

    def _leader_reference(self, now: float) -> tuple[Kinematics, UnicyclePose, Heading]:
        """The path at the leader's own mission time, which only runs while the leader sees
        its fleet: cut off from every robot (its router gone, say), the leader stops too, and
        it carries on from there when they return."""
        path_time = 0.0
        if self.mission_t0 is not None:
            in_sight = self._fleet_in_sight()
            if not in_sight and not self._paused:
                log.warning("no robot of the fleet in sight; the leader stops")
                self._paused_since = now
            elif in_sight and self._paused:
                log.info("the fleet is back in sight; carrying on")
                self._paused_total_s += now - self._paused_since
            self._paused = not in_sight
            path_time = (self._paused_since if self._paused else now) - self.mission_t0 - self._paused_total_s
        state: LeaderState = self.path.at(path_time)
        if self._paused:
            state = LeaderState(state.x_m, state.y_m, state.theta_rad, 0.0, 0.0, 0.0, 0.0)
        point = state.kinematics()
        pose = UnicyclePose(
            np.asarray(state.x_m),
            np.asarray(state.y_m),
            np.asarray(state.theta_rad),
            np.asarray(state.v_mps),
            np.asarray(state.omega_radps),
        )
        return point, pose, Heading(state.theta_rad, state.omega_radps, state.domega_radps2)

    # ----- one control period -------------------------------------------------------------
    def _external_reference(
        self, now: float, pose: MeasuredPose | None
    ) -> tuple[Kinematics, UnicyclePose, Heading] | None:
        """An external leader's reference is its own measured motion, v̇ and ω̇ estimated."""
        if pose is None or now - pose.t_s > self.config.fleet.stale_after_s:
            return None
        dv, domega = self._dv.update(pose.t_s, pose.v_mps), self._domega.update(pose.t_s, pose.omega_radps)
        x, y, theta = extrapolated_pose(pose, now)
        state = LeaderState(x, y, theta, pose.v_mps, pose.omega_radps, dv, domega)
        unicycle = UnicyclePose(*(np.asarray(v) for v in (x, y, theta, pose.v_mps, pose.omega_radps)))
        return state.kinematics(), unicycle, Heading(theta, pose.omega_radps, domega)

    def _drive_external(self, now: float) -> None:
        """Pass a driver's teleop on to the vehicle (a sim bridge; an observing MAVLink bridge ignores it)."""
        teleop = self._teleop
        fresh = teleop is not None and -1.0 < now - teleop.t <= self.config.fleet.stale_after_s
        if fresh and teleop is not None:
            self.bridge.send(teleop.v, teleop.omega)
        else:
            self.bridge.send(0.0, 0.0)
        if self.state != "external":
            log.info("external: the leader is driven by someone else; its motion is the fleet's reference")
        self.state, self.detail = "external", "" if fresh else "no driver"

    def _reference(
        self, now: float, pose: MeasuredPose | None = None
    ) -> tuple[Kinematics, UnicyclePose, Heading] | None:
        if self.external:
            return self._external_reference(now, pose)
        if self.is_leader:
            return self._leader_reference(now)
        actual = None
        parent_pose = self.source.parent_pose
        if parent_pose is not None and self.source.fresh(parent_pose.t, now):
            x, y, _ = extrapolated_pose(
                MeasuredPose(
                    parent_pose.t, parent_pose.x, parent_pose.y, parent_pose.theta, parent_pose.v, parent_pose.omega
                ),
                now,
            )
            actual = np.array([x, y])
        chosen = self.source.choose(now, actual)
        source = None if chosen is None else chosen.source
        if source != self._source_number and source is not None:
            robots = self.formation.hierarchy.robots
            if source != self.source.parent:
                parent = robots[self.source.parent]  # type: ignore[index]
                heard = self.source.parent in self.source.latest
                (log.warning if heard else log.info)(
                    "reference from %s, standing in for %s%s",
                    robots[source].label,
                    parent.label,
                    "" if heard else " (not heard yet)",
                )
            elif self._source_number is not None:
                log.info("reference from %s again", robots[source].label)
        self._source_number = source
        if chosen is None:
            return None
        return chosen.point, chosen.pose, chosen.heading

    def _hold(self, state: str, detail: str, message: str) -> None:
        self.bridge.send(0.0, 0.0)
        if state != self.state:
            (log.info if state == "waiting" else log.warning)("%s: %s", state, message)
        self.state, self.detail = state, detail

    def step(self, now: float | None = None) -> None:
        """One control step at `now` (the clock's reading if not given)."""
        now = self.clock() if now is None else now
        self._drain(now)
        pose = self.bridge.latest_pose()
        if pose is not None:
            self.pose_pub.put(
                encode(
                    Pose(t=pose.t_s, x=pose.x_m, y=pose.y_m, theta=pose.theta_rad, v=pose.v_mps, omega=pose.omega_radps)
                )
            )
        reference = self._reference(now, pose)
        if self.external:
            self._drive_external(now)
            if reference is not None:
                point, target, heading = reference
                self.reference_pub.put(encode(reference_message(now, point, target, heading)))
            return
        if reference is None:
            self.counters.stale_periods += 1
            newest = max((r.t for r in self.source.latest.values()), default=None)
            if newest is None:
                self._hold("waiting", "no reference yet", "holding still until a reference arrives")
            else:
                self._hold(
                    "stale", "reference stale", f"stopping the robot (newest reference {now - newest:.2f} s old)"
                )
            return
        point, target, heading = reference
        self.reference_pub.put(encode(reference_message(now, point, target, heading)))
        if pose is None:
            self._hold("no-pose", "no pose from vehicle", "stopping the robot (no pose from the vehicle yet)")
            return
        if self.mission_t0 is None and bool(at_rest(target)):
            self._hold("waiting", "waiting for the fleet to start", "holding still until the leader sets off")
            return
        x, y, theta = extrapolated_pose(pose, now)
        v, omega, error_m = steer(x, y, theta, target, self.gains, self.rest)
        self.bridge.send(float(v), float(omega))
        self._last_error_m = float(error_m)
        health = self.bridge.health()
        state = "paused" if self._paused else "running" if health.ok else "degraded"
        if state != self.state:
            log.info("%s: tracking %s", state, "the leader's path" if self.is_leader else "its virtual leader")
        self.state, self.detail = state, "" if health.ok else health.detail

    def _publish_status(self, now: float) -> None:
        health = self.bridge.health()
        status = Status(
            t=now,
            state=self.state,
            detail=self.detail[:200],
            tracking_error_m=self._last_error_m,
            rejected=self.counters.rejected,
            bridge=health.state,
            armed=health.armed,
            mode=health.mode[:32],
            link_age_s=max(0.0, health.link_age_s),
            missed_periods=self.counters.missed_periods,
            reference_from=""
            if self._source_number is None
            else str(self.formation.hierarchy.robots[self._source_number].label),
        )
        self.status_pub.put(encode(status))

    @property
    def reference_source(self) -> int | None:
        """The robot whose virtual leader this one's was built on in the last period."""
        return self._source_number

    def declare(self) -> None:
        """Declare publishers, subscribers, queryables and, last, the liveliness token."""
        self._declare()
        self._started_wall = self.clock()
        tick = time.monotonic()
        self._next_status = tick + self.status_phase_s
        self._next_sync = tick + SYNC_PERIOD_S + self.status_phase_s

    def tick(self) -> None:
        """One control period: the leader's duties, the control step, status and sync when due."""
        now = self.clock()
        if self.is_leader:
            if self.mission_t0 is None:
                self._maybe_set_off(now, self._started_wall)
            self._publish_due_commands(now)
        self.step(now)
        self.counters.periods += 1
        tick = time.monotonic()
        if tick >= self._next_status:
            self._publish_status(self.clock())
            self._next_status = tick + STATUS_PERIOD_S
        if tick >= self._next_sync:
            self._query_formation()
            if self.mission_t0 is None and not self.is_leader:
                self._query_mission()
            self._next_sync = tick + SYNC_PERIOD_S

    def close(self) -> None:
        """Stop the vehicle, say so, and undeclare the liveliness token."""
        self.state = "stopped"
        try:
            self.bridge.stop()
        finally:
            self._publish_status(self.clock())
            self.token.undeclare()

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """Run until `stop` is set (or for `duration_s`), then stop the vehicle and undeclare."""
        self.declare()
        try:
            for missed in Pacer(self.config.period_s).periods(stop, duration_s):
                self.counters.missed_periods += missed
                self.tick()
        finally:
            self.close()
