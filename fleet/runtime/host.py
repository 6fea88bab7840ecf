"""`fleet host`: several robots' agents in one process, on one zenoh session, stepped in one loop.

A per-robot process is the real shape of the fleet; a host is for carrying many simulated robots
on one machine (benchmarks, large demos) without changing the wire: each robot still publishes
its own pose, reference, status and liveliness token under its own keys. One period of the loop
steps every robot once, so a period missed by the host is missed by each of its robots and
counted in each one's `missed_periods`.

Vectorised (the default, `batch.py`): the followers' virtual leaders and commands are computed
as arrays, generation by generation, and a robot whose reference robot lives in this host builds
on that robot's virtual leader of the same period (no period of delay inside a host; every
reference still goes on the wire). `vectorised=False` is a test oracle, never used by `fleet
host`: it steps each agent in turn, in the order given, each hearing its reference robot over
zenoh, the per-agent path the batched one is checked against (tests/unit/test_host_batch.py,
test_link_sync.py). Vectorised, the host's `SimBridge` vehicles are carried on as one array of the
same model (`sim_fleet.py`), integrated once a period from where each one stood, and what the
robots hear (formation commands, the mission, liveliness, their ancestors' references) is heard
once for all of them (`host_ears.py`: one subscriber per key, not one per robot per key).

With `trace` set the host also publishes, per robot and step, a `Trace` on
`fleet/<name>/trace/<level>/<i>/<j>`: when the step started (its reference's `t`), when its
command was issued, which reference it used and when that reference reached this process.
Nothing else reads these; bench/latency.py does. Off by default, so the wire is unchanged.

The host's robots hold the same formation book, so one of them (the first) declares the formation
queryable and sends the formation sync for all, and what it learns goes into every book. A host
without the leader steps as soon as the reference its top robots build on arrives (`wake`: the
cascade across hosts, as an agent in its own process does), its period still the bound.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from bridges.sim import SimBridge
from bridges.sim_state import SAVE_PERIOD_S, state_path
from fleet.config import FleetConfig
from fleet.contract.bridge import Bridge, MeasuredPose
from fleet.contract.kept import Kept
from fleet.contract.keys import Keys
from fleet.contract.wire import Reference, Trace, WireError, decode, encode
from fleet.core.hierarchy import Label
from fleet.runtime.agent import STATUS_PERIOD_S, Agent
from fleet.runtime.batch import BatchedStep, Step
from fleet.runtime.fleet_time import FleetTime
from fleet.runtime.host_ears import HostEars, ReferenceDecoder
from fleet.runtime.link import Counters, LinkMode
from fleet.runtime.pacing import Pacer, Wake
from fleet.runtime.safety_layer import Neighbourhood
from fleet.runtime.sim_fleet import SimFleet
from fleet.runtime.watch_batch import WatchBatch

log = logging.getLogger("fleet.runtime.host")

TRACE_KEEP = 64  # arrival times kept per reference key


class _StepClock:
    """The agent's clock, remembering the first reading after `arm()` (the step's `now`)."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self._clock = clock
        self.armed = False
        self.first = 0.0

    def arm(self) -> None:
        self.armed = True

    def __call__(self) -> float:
        value = self._clock()
        if self.armed:
            self.first, self.armed = value, False
        return value


@dataclass
class _Hosted:
    agent: Agent
    clock: _StepClock
    trace_pub: Any = None


class _Arrivals:
    """When each reference (key, t) reached this process: a callback subscriber per parent."""

    def __init__(self, session: zenoh.Session, keys: list[str], clock: Callable[[], float]) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._seen: dict[str, OrderedDict[float, float]] = {key: OrderedDict() for key in keys}
        self._subs = [session.declare_subscriber(key, self._on_sample) for key in keys]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        now = self._clock()
        try:
            t = decode(Reference, sample.payload.to_bytes()).t
        except WireError:
            return
        seen = self._seen.get(str(sample.key_expr))
        if seen is None:
            return
        with self._lock:
            seen[t] = now
            while len(seen) > TRACE_KEEP:
                seen.popitem(last=False)

    def at(self, key: str, t: float) -> float:
        with self._lock:
            seen = self._seen.get(key)
            return 0.0 if seen is None else seen.get(t, 0.0)

    def undeclare(self) -> None:
        for sub in self._subs:
            sub.undeclare()


class Host:
    """The agents of `labels`, sharing `session`; `bridges[k]` drives robot `labels[k]`."""

    def __init__(
        self,
        config: FleetConfig,
        labels: Sequence[Label],
        session: zenoh.Session,
        bridges: Sequence[Bridge],
        clock: Callable[[], float] = time.time,
        trace: bool = False,
        monotonic: Callable[[], float] = time.monotonic,
        fleet_time: FleetTime | None = None,
        vectorised: bool = True,
        restarts: int = 0,
        kept: bool = False,
    ) -> None:
        """`kept` (under `fleet launch`): what a restart needs is kept on disk, the vectorised vehicles'
        poses and the leader's place on its path; with `restarts` too, they start from there."""
        if len(labels) != len(bridges) or not labels:
            raise ValueError("a host needs one bridge per robot and at least one robot")
        self.config = config
        self.session = session
        self.trace = trace
        self._clock = clock
        self.hosted = []
        # Vectorised, the host's sim vehicles become one array of the same model (`sim_fleet.py`).
        sims = _sim_fleet(config, labels, bridges, clock, kept, restarts > 0) if vectorised else (None, [])
        self.sim_fleet, self._sim_bridges = sims
        if self.sim_fleet is not None:
            vehicles = iter(self.sim_fleet.vehicles)
            bridges = [next(vehicles) if isinstance(b, SimBridge) else b for b in bridges]
        # One neighbourhood (every pose and obstacle heard once) for every hosted robot's safety layer.
        self.neighbourhood = Neighbourhood(config, Counters())
        waker = _waker(config, labels)
        self.wake = None if waker is None else Wake()
        """Set when the reference the host's top robots build on arrives (None: the host has the leader)."""
        decoder = ReferenceDecoder() if vectorised else None
        self.watch = WatchBatch(session, Keys(config.fleet.name), labels[0])
        """Every hosted robot's pose and reference of a period, on one key while a watcher listens."""
        for k, (label, bridge) in enumerate(zip(labels, bridges, strict=True)):
            step_clock = _StepClock(clock)
            mode = _link_mode(config, label, k, len(labels), waker, self.wake, decoder)
            agent = Agent(
                config,
                label,
                session,
                bridge,
                step_clock,
                monotonic,
                fleet_time,
                self.neighbourhood,
                link_mode=mode,
                restarts=restarts,
                kept=kept,
                batch=self.watch,
            )
            self.hosted.append(_Hosted(agent, step_clock))
        self.agents = [h.agent for h in self.hosted]
        self.agents[0].link.serve_books([agent.link for agent in self.agents])  # one formation queryable and sync
        self.ears: HostEars | None = None
        """Vectorised: one subscriber per key for every hosted robot (`host_ears.py`)."""
        if decoder is not None:
            self.ears = HostEars(session, [agent.link for agent in self.agents], waker, self.wake)
        self.neighbourhood.counters = self.agents[0].counters  # its rejections show in the first robot's status
        self._arrivals: _Arrivals | None = None
        self.fleet_time = fleet_time
        self.batch = BatchedStep(config, self.agents, clock, self.sim_fleet, trace, self.ears) if vectorised else None

    def declare(self) -> None:
        """Declare every agent (their statuses and syncs spread over their periods), and the traces."""
        if self.ears is not None:  # before any robot's token
            self.ears.declare()
        self.watch.declare()
        for hosted in self.hosted:
            hosted.agent.declare()
        if self.config.safety.on(self.config.robot):
            self.neighbourhood.declare(self.session)
        if self.trace:
            robots = self.config.hierarchy.robots
            keys = self.agents[0].keys
            sources = sorted({n for a in self.agents for n in a.source.ancestors})
            self._arrivals = _Arrivals(self.session, [keys.reference(robots[n].label) for n in sources], self._clock)
            for hosted in self.hosted:
                hosted.trace_pub = self.session.declare_publisher(
                    keys.trace(hosted.agent.label), congestion_control=zenoh.CongestionControl.DROP
                )

    def tick(self, missed: int = 0) -> None:
        """One period of every robot, told of the `missed` periods before this one."""
        if self.batch is not None:
            check = None if self.fleet_time is None else self.fleet_time.check()
            self.batch.tick(missed, check)
            if self.trace:
                for hosted, step in zip(self.hosted, self.batch.steps, strict=True):
                    self._publish_batched_trace(hosted, step, self.batch.now)
        else:
            for hosted in self.hosted:
                hosted.agent.counters.missed_periods += missed
                hosted.clock.arm()
                hosted.agent.tick()
                if self.trace:
                    self._publish_trace(hosted, self._clock())
        self.watch.flush()

    def close(self) -> None:
        """Stop every vehicle and undeclare every agent, whatever one of them raises."""
        if self._arrivals is not None:
            self._arrivals.undeclare()
        for agent in self.agents:
            try:
                agent.close()
            except Exception as error:  # one robot's failing bridge must not keep the others going
                log.error("robot %s: stopping it failed: %s", agent.label, error)
        self.neighbourhood.close()
        self.watch.close()
        if self.ears is not None:
            self.ears.close()
        for bridge in self._sim_bridges:  # the vehicles the sim fleet stood in for
            bridge.stop()

    def _publish_trace(self, hosted: _Hosted, command_s: float) -> None:
        agent = hosted.agent
        src, src_t, src_rx = -1, 0.0, 0.0
        number = agent.reference_source
        latest = agent.source.latest
        if number is not None and number in latest:
            src, src_t = int(number), float(latest[number].t)
            if self._arrivals is not None:
                robots = self.config.hierarchy.robots
                src_rx = self._arrivals.at(agent.keys.reference(robots[number].label), src_t)
        hosted.trace_pub.put(encode(Trace(t=hosted.clock.first, cmd=command_s, src=src, src_t=src_t, src_rx=src_rx)))

    def _publish_batched_trace(self, hosted: _Hosted, step: Step, now: float) -> None:
        """The trace of a batched step: a reference built in this host arrived when it was built."""
        src_rx = step.source_rx
        if step.source >= 0 and src_rx == 0.0 and self._arrivals is not None:  # heard from the wire
            key = hosted.agent.keys.reference(self.config.hierarchy.robots[step.source].label)
            src_rx = self._arrivals.at(key, step.source_t)
        # A robot held this period (no fleet time, no reference) handed its bridge a stop at `now`, not a command
        # stamped earlier (or never: 0, which no Trace may carry).
        trace = Trace(t=now, cmd=max(step.command_s, now), src=step.source, src_t=step.source_t, src_rx=src_rx)
        hosted.trace_pub.put(encode(trace))

    def run(
        self, stop: threading.Event, duration_s: float | None = None, alive: Callable[[], None] | None = None
    ) -> None:
        """Run every agent until `stop` (or for `duration_s`), then stop each vehicle and undeclare;
        `alive` is called after every period (systemd's watchdog)."""
        self.declare()
        try:
            for missed in Pacer(self.config.period_s).periods(stop, duration_s, self.wake):
                self.tick(missed)
                if alive is not None:
                    alive()
        finally:
            self.close()


def _waker(config: FleetConfig, labels: Sequence[Label]) -> int | None:
    """The robot whose reference wakes the host's loop: the parent of the host's top robots (whose parent
    lives elsewhere), or when they have several, the one most of them build on (one wake a period, not one
    per parent). None when the host carries the leader: it steps on its period."""
    parents = [_parent_of(config, label) for label in labels]
    hosted = {config.hierarchy.by_label(label).number for label in labels}
    roots = [parent for parent in parents if parent not in hosted]
    if any(parent is None for parent in roots):
        return None
    return Counter(roots).most_common(1)[0][0]


def _parent_of(config: FleetConfig, label: Label) -> int | None:
    """The robot `label`'s reference source builds on first (`ReferenceSource.parent`)."""
    parent = config.hierarchy.parent(config.hierarchy.by_label(label).number)
    return None if parent is None else parent.number


def _link_mode(
    config: FleetConfig,
    label: Label,
    k: int,
    count: int,
    waker: int | None,
    wake: Wake | None,
    decoder: ReferenceDecoder | None,
) -> LinkMode:
    """How hosted robot k of `count` hears: its status and syncs spread over the period, the first syncing
    for all. Vectorised (`decoder`), the host's ears hear for it and its references wait undecoded until a
    step reads them (most build on an in-host parent's), the parent's too: a batch step takes it first.
    Per agent (the test oracle), it hears for itself, and a top robot built on `waker` wakes the host."""
    phase_s = STATUS_PERIOD_S * k / count
    if decoder is not None:
        return LinkMode(hears=False, syncs=k == 0, lazy_references=True, status_phase_s=phase_s, decoder=decoder)
    parent = _parent_of(config, label)
    wakes = wake is not None and parent == waker
    follower = parent is not None
    return LinkMode(
        syncs=k == 0,
        wake_on_reference=wakes,
        lazy_references=follower,
        eager_parent=follower,
        status_phase_s=phase_s,
        wake=wake if wakes else None,
    )


def _sim_fleet(
    config: FleetConfig,
    labels: Sequence[Label],
    bridges: Sequence[Bridge],
    clock: Callable[[], float],
    kept: bool,
    resume: bool,
) -> tuple[SimFleet | None, list[SimBridge]]:
    """One array for the host's sim bridges, from where each vehicle stands, with the fleet's limits
    (those `bridge_factory` gives every `SimBridge`); None when the host has none. `kept`: their poses
    on disk in one file named for the host's first robot; `resume`: they start from there."""
    sims = [b for b in bridges if isinstance(b, SimBridge)]
    if not sims:
        return None, []
    poses = [b.latest_pose() for b in sims]
    if not kept:
        return SimFleet(poses, config.robot.limits(), clock), sims
    memory = Kept(state_path(config.fleet.name, f"host-{labels[0].key()}"), 3 * len(sims), SAVE_PERIOD_S)
    stood = memory.load() if resume else None
    if stood is not None:
        xyt = [stood[3 * k : 3 * k + 3] for k in range(len(poses))]
        poses = [MeasuredPose(p.t_s, x, y, theta, 0.0, 0.0) for p, (x, y, theta) in zip(poses, xyt, strict=True)]
        log.info("the host's %d sim vehicles start where the last host left them", len(poses))
    return SimFleet(poses, config.robot.limits(), clock, memory), sims


def parse_robots(config: FleetConfig, text: str) -> list[Label]:
    """`L/I/J,L/I/J,...` as labels of this fleet, in the order given; ValueError naming a bad one."""
    known = set(config.robot_labels())
    labels = []
    for part in (p for p in text.split(",") if p.strip()):
        label = Label.parse(part)
        if label not in known:
            raise ValueError(f"no robot {label} in fleet {config.fleet.name}")
        if label in labels:
            raise ValueError(f"robot {label} given twice")
        labels.append(label)
    if not labels:
        raise ValueError("name at least one robot")
    return labels
