"""What the gateway knows of the fleet: each robot's newest pose, reference and status.

Poses and references come in each process's batch (`batch/...`, one sample a process a period: a
watcher subscribed to `pose/**` and `reference/**` would make every leaf put its reference for it),
statuses on their own keys. zenoh's callbacks only keep the newest payload of each key (a dict
assignment); the gateway's loop opens and decodes, once a period, only what changed since. A payload
that does not decode is refused and counted, and the robot's last good message is kept, as
everywhere on the fleet's wire.
"""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Sequence

import zenoh

from fleet.contract.keys import Keys
from fleet.contract.wire import Pose, Reference, Status, WireError, decode
from fleet.core.hierarchy import Label
from fleet.observe.batches import BatchReader
from fleet.ops.status import loop_rate_hz

STATUS_STALE_S = 2.0
"""A robot whose status is older than this (four statuses at 2 Hz) is STALE on /diagnostics."""
POSE_STALE_S = 2.0
"""A robot whose pose is older than this is no longer published (it is gone; /diagnostics says so)."""


class FleetView:
    """The fleet's robots as last heard; subscribe with `subscribe`, read after `update`."""

    def __init__(self, keys: Keys, labels: list[Label], groups: Sequence[Sequence[Label]]) -> None:
        """`groups`: the robots of each of the fleet's processes (`host_groups`), whose batches are opened."""
        self.keys = keys
        self.labels = labels
        self._known = set(labels)
        self._batches = BatchReader(keys, groups)
        self._raw: dict[tuple[str, Label], bytes] = {}
        self._decoded: dict[tuple[str, Label], bytes] = {}
        self._lock = threading.Lock()
        self.poses: dict[Label, Pose] = {}
        self.references: dict[Label, Reference] = {}
        self.statuses: dict[Label, Status] = {}
        self.previous_status: dict[Label, Status] = {}
        self.status_heard_s: dict[Label, float] = {}
        self.refused: Counter[str] = Counter()
        self._subscribers: list[zenoh.Subscriber[None]] = []

    def subscribe(self, session: zenoh.Session) -> None:
        for key in (self.keys.every_batch, self.keys.every("status")):
            self._subscribers.append(session.declare_subscriber(key, self._on_sample))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        parsed = self.keys.parse(str(sample.key_expr))
        if parsed is None or parsed.label not in self._known:
            return
        with self._lock:
            self._raw[(parsed.kind, parsed.label)] = sample.payload.to_bytes()

    def update(self, now_s: float) -> None:
        """Decode what arrived since the last update (`now_s`: this host's clock, for status ages)."""
        with self._lock:
            fresh = [(key, raw) for key, raw in self._raw.items() if self._decoded.get(key) is not raw]
            self._decoded.update(fresh)
        for (kind, label), raw in self._opened(fresh):
            try:
                if kind == "pose":
                    self.poses[label] = decode(Pose, raw)
                elif kind == "reference":
                    self.references[label] = decode(Reference, raw)
                else:
                    status = decode(Status, raw)
                    if label in self.statuses:
                        self.previous_status[label] = self.statuses[label]
                    self.statuses[label] = status
                    self.status_heard_s[label] = now_s
            except WireError:
                self.refused[f"fleet {kind}"] += 1

    def _opened(self, fresh: list[tuple[tuple[str, Label], bytes]]) -> list[tuple[tuple[str, Label], bytes]]:
        """Each batch among `fresh` as the (kind, robot) payloads it holds; a batch refused is counted."""
        opened: list[tuple[tuple[str, Label], bytes]] = []
        for (kind, label), raw in fresh:
            if kind != "batch":
                opened.append(((kind, label), raw))
                continue
            try:
                batch = self._batches.open(self.keys.batch(label), raw)
            except WireError:
                self.refused["fleet batch"] += 1
                continue
            self.refused["fleet batch"] += batch.strangers
            for robot_key, data in batch.pairs():
                robot = self.keys.label_of(robot_key)
                if robot in self._known:
                    opened.append(((robot_key.split("/")[2], robot), data))
        return opened

    def status_stale(self, label: Label, now_s: float) -> bool:
        heard = self.status_heard_s.get(label)
        return heard is None or now_s - heard > STATUS_STALE_S

    def loop_rate_hz(self, label: Label) -> float | None:
        """The robot's control-loop rate over its last two statuses (as `fleet status` reckons it)."""
        first, last = self.previous_status.get(label), self.statuses.get(label)
        return None if first is None or last is None else loop_rate_hz(first, last)
