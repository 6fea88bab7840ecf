"""A live recorder's intake: samples queued as they arrive, written in batches by the recorder's thread.

zenoh's threads only append (arrival time, key, payload bytes) to a queue, so a recorder busy
compressing a chunk never holds up the session. The recorder's thread drains the queue every
`DRAIN_PERIOD_S` and writes what it holds in arrival order. Poses and references, nearly every
message of a fleet, come in each process's batch (`batch/...`, `batches.py`): opened, each payload
is taken as if it had come on its own robot's key, a family at a time. They are read straight from
their fixed msgpack layout (`read_fields`, `RowDecoder` for a batch's) into arrays and written as
JSON by `JsonRows`, a batch's family at a time: no map, no model, no `json.dumps` (a fraction of the
cost, measured in docs/benchmarks.md, "Watching"); a payload laid out otherwise goes through the
models, as every other family does. What arrived, was written, was left out or refused is counted
in a `Ledger`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import msgpack
import zenoh

from fleet.contract.keys import Keys, parse_key
from fleet.contract.wire import (
    FAST_FIELDS,
    Liveliness,
    Message,
    Pose,
    Reference,
    Status,
    WireError,
    decode,
    model_for_key,
    read_fields,
)
from fleet.contract.wire_rows import RowDecoder
from fleet.core.hierarchy import Label
from fleet.observe.batches import CACHED_SHAPES, BatchReader, Family
from fleet.observe.json_rows import JsonRows
from fleet.observe.record_ledger import Ledger, RobotTally
from fleet.observe.record_options import RateGate, RecordOptions

log = logging.getLogger("fleet.observe.record")

DRAIN_PERIOD_S = 0.05
MAX_BACKLOG_BYTES = 100_000_000
"""Samples arriving while this much payload waits are dropped on arrival and counted (`overflowed`; a
process's batch is one sample): a recorder that cannot keep up loses messages, never the memory of the
machine."""
CHECK_EVERY = 16
"""Samples between two looks at the clock and the stop event while draining."""
FINAL_DRAIN_S = 1.0
"""What a stopping recorder spends on its backlog before it finishes the file (the launcher and the
recorder's own watchdog end it 4-5 s after SIGTERM)."""


@dataclass(frozen=True, slots=True)
class Kept:
    """Of a batch's family of given robots, those the options keep: their keys, routes, places among the
    family (None: all), and (poses) their robots' tallies."""

    topics: tuple[str, ...]
    routes: list[Route]
    places: list[int] | None
    tallies: list[RobotTally]


@dataclass(frozen=True, slots=True)
class Route:
    """What the intake does with one key: its family, robot, model, rate limit, and whether it is kept."""

    kind: str
    label: Label | None
    model: type[Message] | None
    period_s: float | None
    kept: bool
    fast: bool
    """A model of FAST_FIELDS: read from its fixed layout, written by `JsonRows`."""


class Intake:
    """Queue on arrival, write on `drain`; counts in `ledger` (the recording's written counts inside)."""

    def __init__(
        self, recording: Any, keys: Keys, options: RecordOptions, groups: Sequence[Sequence[Label]] = ()
    ) -> None:
        """`groups`: the robots of each of the fleet's processes (`host_groups`), whose batches are opened."""
        self.recording = recording
        self.keys = keys
        self.options = options
        self.batches = BatchReader(keys, groups)
        self._rows = {Pose: RowDecoder(Pose), Reference: RowDecoder(Reference)}
        self._json = {model: JsonRows(model) for model in FAST_FIELDS}
        self._tallies: dict[str, RobotTally] = {}
        """Per pose key, its robot's tally in the ledger."""
        self._kept: dict[tuple[type[Message], tuple[str, ...]], Kept] = {}
        """Per family and batch shape (`Family.topics`), what is kept of it."""
        self.ledger = Ledger(written=recording.written)
        self._queue: deque[tuple[float, str, bytes | bool]] = deque()
        self._arrived_bytes = 0
        self._taken_bytes = 0
        self._routes: dict[str, Route] = {}
        self._gate = RateGate(options.rate_hz)
        self._cell_prefix = keys.every_cell.removesuffix("**")
        self.mission_heard = threading.Event()

    # ----- zenoh's threads ---------------------------------------------------------------------
    def arrived(self, sample: zenoh.Sample) -> None:
        """A subscriber's callback: the sample queued, nothing else."""
        if self._arrived_bytes - self._taken_bytes < MAX_BACKLOG_BYTES:  # each counter written by one thread
            payload = sample.payload.to_bytes()
            self._queue.append((time.time(), str(sample.key_expr), payload))
            self._arrived_bytes += len(payload)
        else:
            self.ledger.overflowed += 1

    def put(self, log_time_s: float, key: str, payload: bytes) -> None:
        """A payload on `key` at `log_time_s`, as `arrived` queues it (tests, replays)."""
        self._queue.append((log_time_s, key, payload))
        self._arrived_bytes += len(payload)

    def alive(self, label: Label, alive: bool) -> None:
        """A liveliness watcher's callback: the change queued."""
        if self.options.admits(label):
            self._queue.append((time.time(), self.keys.alive(label), alive))

    # ----- the recorder's thread ---------------------------------------------------------------
    def drain(self, within_s: float | None = None, stop: threading.Event | None = None) -> int:
        """Write everything queued so far, in arrival order; returns how many were taken. With `within_s`
        (a recorder told to stop), what is still waiting after that long is dropped and counted
        (`overflowed`): a finished file soon beats a complete one the launcher kills unfinished. With
        `stop`, the drain ends early once it is set, the rest left for the final drain: a recorder far
        behind would otherwise still be writing its backlog when its watchdog ends it, the file unfinished."""
        queue = self._queue
        waiting = len(queue)
        self.ledger.backlog_max = max(self.ledger.backlog_max, waiting)
        take = self._take
        deadline = None if within_s is None else time.monotonic() + within_s
        for done in range(waiting):
            if done % CHECK_EVERY == 0 and done:  # a process's batch is hundreds of messages: look often
                if deadline is not None and time.monotonic() > deadline:
                    self.ledger.overflowed += len(queue)
                    self._taken_bytes = self._arrived_bytes  # nothing waits: what comes now is queued
                    queue.clear()
                    return done
                if stop is not None and stop.is_set():
                    return done
            log_time_s, key, payload = queue.popleft()
            if type(payload) is bytes:
                self._taken_bytes += len(payload)
            take(log_time_s, key, payload)
        return waiting

    def _take(self, log_time_s: float, key: str, payload: bytes | bool) -> None:
        route = self._routes.get(key)
        if route is None:
            route = self._routes[key] = self._route(key)
        if not route.kept:
            return
        ledger = self.ledger
        if route.kind == "batch":
            self._take_batch(key, payload, log_time_s)  # type: ignore[arg-type]
            return
        ledger.received[key] += 1
        if isinstance(payload, bool):
            self.recording.write(key, Liveliness(t=log_time_s, alive=payload), log_time_s=log_time_s)
            return
        if route.kind == "pose" and route.label is not None:
            ledger.pose(route.label)
        values = read_fields(route.model, payload) if route.fast else None  # type: ignore[arg-type]
        if values is not None:
            if route.period_s is not None and not self._gate.due(key, route.period_s, values[0]):
                ledger.rate_limited[key] += 1
                return
            data = self._json[route.model].encode_one(values)  # type: ignore[index]
            self.recording.write_values(key, route.model, values, data, log_time_s)
            return
        self._take_slow(route, key, payload, log_time_s)

    def _take_batch(self, key: str, payload: bytes, log_time_s: float) -> None:
        """A process's batch: each robot's payload in it taken as if it had come on its own key."""
        ledger = self.ledger
        ledger.batches[key] += 1
        try:
            opened = self.batches.open(key, payload)
        except WireError:
            ledger.refused[key] += 1
            return
        if opened.strangers:
            ledger.refused[key] += opened.strangers
        for model, family in ((Pose, opened.poses), (Reference, opened.references)):
            if family.topics:
                self._take_rows(model, family, log_time_s)

    def _take_rows(self, model: type[Message], family: Family, log_time_s: float) -> None:
        """A batch's payloads of one family, as `_take` takes each, read and written together."""
        ledger = self.ledger
        kept = self._kept.get((model, family.topics))
        if kept is None:
            kept = self._keep(model, family.topics)
        topics, routes = kept.topics, kept.routes
        if not topics:
            return
        payloads = family.payloads if kept.places is None else [family.payloads[n] for n in kept.places]
        ledger.received.update(topics)
        for tally in kept.tallies:
            tally.poses += 1
        values, good = self._rows[model].read(payloads)
        period_s = routes[0].period_s  # one family: one rate
        if period_s is not None or not all(good):
            written: list[int] = []
            for n, robot_key in enumerate(topics):
                if not good[n]:  # laid out otherwise: through the model
                    self._take_slow(routes[n], robot_key, payloads[n], log_time_s)
                elif period_s is not None and not self._gate.due(robot_key, period_s, float(values[n, 0])):
                    ledger.rate_limited[robot_key] += 1
                else:
                    written.append(n)
            topics, values = tuple(topics[n] for n in written), values[written]
        self.recording.write_rows(model, topics, values, self._json[model].encode(values), log_time_s)

    def _keep(self, model: type[Message], topics: tuple[str, ...]) -> Kept:
        """What `_take_rows` keeps of a batch's family of these robots (its options' filters applied)."""
        if len(self._kept) >= CACHED_SHAPES:
            self._kept.clear()
        routes = self._routes
        for topic in topics:
            if topic not in routes:
                routes[topic] = self._route(topic)
        places = [n for n, topic in enumerate(topics) if routes[topic].kept]
        tallies = []
        if model is Pose:
            for n in places:
                label = routes[topics[n]].label
                if label is not None:
                    tally = self._tallies.get(topics[n])
                    if tally is None:
                        tally = self._tallies[topics[n]] = self.ledger.tally(label)
                    tallies.append(tally)
        kept = Kept(
            tuple(topics[n] for n in places),
            [routes[topics[n]] for n in places],
            None if len(places) == len(topics) else places,
            tallies,
        )
        self._kept[model, topics] = kept
        return kept

    def _take_slow(self, route: Route, key: str, payload: bytes, log_time_s: float) -> None:
        """A family without a fixed layout (or a payload laid out otherwise): through its model."""
        ledger = self.ledger
        if route.model is None:
            data = _map_or_none(payload)
            if data is None:
                ledger.refused[key] += 1
            else:
                self.recording.write_schemaless(key, data, log_time_s)
            return
        try:
            message = decode(route.model, payload)
        except WireError:
            ledger.refused[key] += 1
            return
        if route.kind == "mission":
            self.mission_heard.set()
        if route.kind == "status" and route.label is not None:
            assert isinstance(message, Status)
            ledger.status(route.label, message.periods, message.missed_periods)
        t_s = message_time(message, log_time_s)
        if route.period_s is not None and not self._gate.due(key, route.period_s, t_s):
            ledger.rate_limited[key] += 1
            return
        self.recording.write(key, message, log_time_s=log_time_s)

    def _route(self, key: str) -> Route:
        if key.startswith(self._cell_prefix):  # a pose again under its spatial cell: recorded once, as `pose/...`
            return Route("cell", None, None, None, False, False)
        parsed = parse_key(key)
        kind = parsed.kind if parsed is not None else ""
        label = parsed.label if parsed is not None else None
        kept = label is None or kind == "batch" or self.options.admits(label)  # a batch's robots: each on its own
        model = model_for_key(key)
        return Route(kind, label, model, self._gate.period_s(kind), kept, model in FAST_FIELDS)


def message_time(message: Message, fallback_s: float) -> float:
    """The time a message speaks of: its `t`, a mission's `t0`."""
    for name in ("t", "t0"):
        value = getattr(message, name, None)
        if isinstance(value, float):
            return value
    return fallback_s


def _map_or_none(payload: bytes) -> dict[str, Any] | None:
    try:
        data = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception:  # msgpack raises several unrelated types for garbage
        return None
    return data if isinstance(data, dict) else None
