"""The leader's formation planner, live: the map and the obstacles heard, a replanning step beside the
control loop, its decisions published as ordinary formation commands (docs/planning.md).

A step (`fleet.core.planner.Replanner.step`) can take a few hundred milliseconds where the shape must
change, longer than a control period, so it runs on a worker thread on copies of the formation's
timelines; the loop takes its decision in the first period after it is done: it publishes the commands
(through `FleetLink.publish_command`, signed as any of the leader's), the `plan` message, and applies the
change of path rate. Commands start `lead_s` after the decision was made; one that would start before it
is published (a step slower than its lead) is dropped and the next step decides again.
"""

from __future__ import annotations

import copy
import logging
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor

import zenoh

from fleet.config import FleetConfig
from fleet.contract.planning import heard_map
from fleet.contract.wire import OBSTACLE_KEEP_S, SCHEDULE_LEAD_S, Obstacle, WireError, decode, encode, plan_message
from fleet.core.paths import LeaderPath, LeaderState
from fleet.core.planner.path_clock import PathClock
from fleet.core.planner.replanner import Decision, Replanner
from fleet.core.planner.world_map import WorldMap
from fleet.core.timeline import Timeline
from fleet.runtime.commands import to_message
from fleet.runtime.link import FleetLink

log = logging.getLogger(__name__)


class LivePlanner:
    """The planner of one leader: constructed with its config and link, started when the fleet sets off."""

    def __init__(self, config: FleetConfig, link: FleetLink, path: LeaderPath | None) -> None:
        self.config = config
        self.link = link
        self.path = path
        self.replanner: Replanner | None = None
        self.blocked = ""
        """Why the leader is held short of the way ahead ("" while it is not)."""
        self._heard: dict[str, Obstacle] = {}
        self._pending: dict[str, bytes] = {}
        self._lock = threading.Lock()
        self._sub: object | None = None
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="planner")
        self._running: Future[tuple[Decision, float]] | None = None
        self._slowest_s = 0.0
        """The slowest recent step (decaying): commands lead by twice it, so a loaded machine's slow
        search still publishes them before they start."""

    def declare(self, session: zenoh.Session) -> None:
        self._sub = session.declare_subscriber(self.link.keys.every_obstacle, self._on_obstacle)

    def _on_obstacle(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._pending[str(sample.key_expr)] = sample.payload.to_bytes()

    def set_off(self, t0_s: float, resumed: tuple[float, float, float] | None = None) -> None:
        """The fleet started at `t0_s`: the nominal shapes are the levels' and the schedule's from then.
        `resumed` (mission time, path time, rate): a restarted leader's path clock carries on from there."""
        nominal = [Timeline(level.transform.build()) for level in self.config.levels]
        for level, command in self.config.schedule_commands(t0_s):
            nominal[level - 1].add(command)
        settings = self.config.planner_settings()
        self.replanner = Replanner(self.link.book.formation, nominal, settings, self.path)
        if resumed is not None:
            mission_s, tau_s, rate = resumed
            self.replanner.clock = PathClock.resumed(mission_s, tau_s, rate, settings.stop_s)

    def tick(self, now_s: float, mission_s: float, leader_now: LeaderState | None = None) -> None:
        """Take a finished step's decision; start the next step when one is due."""
        replanner = self.replanner
        if replanner is None:
            return
        running = self._running
        if running is not None and running.done():
            self._running = None
            try:
                decision, compute_s = running.result()
            except Exception:  # a planner that fails says so and leaves the formation as it is
                log.exception("the formation planner failed; the formation stays as it is")
            else:
                self._slowest_s = max(compute_s, 0.9 * self._slowest_s)
                self._take(decision, compute_s, now_s, mission_s)
        if self._running is None and replanner.due(now_s):
            timelines = copy.deepcopy(self.link.book.formation.timelines)
            world = self.config.world_map.merged(heard_map(self._fresh(now_s)))
            lead_s = SCHEDULE_LEAD_S + 2.0 * self._slowest_s
            self._running = self._worker.submit(
                self._step, replanner, now_s, mission_s, timelines, world, leader_now, lead_s
            )

    @staticmethod
    def _step(
        replanner: Replanner,
        now_s: float,
        mission_s: float,
        timelines: list[Timeline],
        world: WorldMap,
        leader_now: LeaderState | None,
        lead_s: float,
    ) -> tuple[Decision, float]:
        began = time.perf_counter()
        decision = replanner.step(now_s, mission_s, timelines, world, leader_now, lead_s)
        return decision, time.perf_counter() - began

    def _fresh(self, now_s: float) -> dict[str, Obstacle]:
        with self._lock:
            pending, self._pending = self._pending, {}
        for key, payload in pending.items():
            try:
                self._heard[key] = decode(Obstacle, payload)
            except WireError as error:
                self.link.counters.rejected += 1
                self.link.warnings.warning("obstacle", f"planner rejected an obstacle on {key}: {error}", now_s)
        for key in [k for k, o in self._heard.items() if now_s - o.t > OBSTACLE_KEEP_S]:
            del self._heard[key]
        return dict(self._heard)

    def _take(self, decision: Decision, compute_s: float, now_s: float, mission_s: float) -> None:
        replanner = self.replanner
        if replanner is None:
            return
        late = [c for _, c in decision.commands if c.start_s < now_s]
        if late:
            log.warning("planner: a decision came %.2f s after its commands were to start; deciding again", compute_s)
            return
        for level, command in decision.commands:
            message = to_message(command).model_copy(update={"by": "planner"})
            self.link.publish_command(level, message, now_s)
        replanner.apply(decision, now_s, mission_s)
        was = self.blocked
        self.blocked = decision.reason if decision.state == "blocked" else ""
        changed = bool(decision.commands) or self.blocked != was or decision.rate is not None
        if changed or decision.state != "clear":
            self.link.session.put(self.link.keys.plan, encode(plan_message(decision, compute_s)))
        if changed:
            targets = ", ".join(
                f"level {level} to phi={c.target.phi:.3f} alpha={c.target.alpha:.3f} beta={c.target.beta:.3f} "
                f"gamma={c.target.gamma:.3f} from +{c.start_s - now_s:.1f} s over {c.duration_s:g} s"
                for level, c in decision.commands
            )
            log.info(
                "planner %s (%.0f ms): %s%s",
                decision.state,
                1e3 * compute_s,
                decision.reason,
                f"; {targets}" if targets else "",
            )

    def close(self) -> None:
        if self.replanner is not None:
            self.replanner.halt = True  # a search under way (seconds at 1000 robots) ends at its next node
        self._worker.shutdown(wait=True, cancel_futures=True)
        if self._sub is not None:
            self._sub.undeclare()  # type: ignore[attr-defined]
            self._sub = None
