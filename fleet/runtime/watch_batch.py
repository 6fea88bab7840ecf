"""A process's batch for watchers: every pose and reference its robots put in one period, on one key.

A recorder or a viewer of a large fleet would otherwise subscribe to two keys a robot: every robot
then puts its reference too (a leaf's goes to nobody else), and the router forwards two samples a
robot a period, 100 000 a second at 1000 robots. Instead a watcher subscribes to `batch/**`, and
each process (an agent, or a host of many robots) puts, at the end of each period, one `Batch` of
the payloads its robots put that period, byte for byte, keyed by robot. It does so only while
someone subscribes there (`Heard`), and then builds every robot's reference for it; nobody watching,
it costs a flag read a robot a period. The per-robot keys are unchanged: a subscriber to
`pose/...` or `reference/...` gets what it always got.
"""

from __future__ import annotations

import time

import zenoh

from fleet.contract.keys import Keys
from fleet.contract.wire import encode_batch
from fleet.core.hierarchy import Label
from fleet.runtime.matching import Heard

READ_EVERY = 25
"""Periods between two readings of the matching status (the listener tells changes at once)."""


class WatchBatch:
    """The payloads put this period (`poses`, `references`: robot label `L/I/J` → bytes), put as one
    `Batch` on `batch/<first>` by `flush` while `heard`."""

    def __init__(self, session: zenoh.Session, keys: Keys, first: Label) -> None:
        self.session = session
        self.key = keys.batch(first)
        self.poses: dict[str, bytes] = {}
        self.references: dict[str, bytes] = {}
        self.heard = False
        """Whether a watcher subscribes (set at once by zenoh's matching listener); False until declared."""
        self._publisher: zenoh.Publisher | None = None
        self._matching: Heard | None = None
        self._periods = 0

    def declare(self) -> None:
        # Dropped rather than queued when the router's queue is full: a watcher never holds up a robot.
        self._publisher = self.session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.DROP)
        self._matching = Heard(self._publisher, self._heard_now)
        self.heard = self._matching.read()

    def _heard_now(self, heard: bool) -> None:
        """A watcher came (or the last went): the robots' next payloads are collected (zenoh's thread)."""
        self.heard = heard

    def flush(self) -> None:
        """Put what this period collected (if anything, and anyone hears it), stamped with this process's
        clock, then start the next."""
        matching = self._matching
        if matching is None:
            return
        if self.poses or self.references:
            if matching.heard:
                self._publisher.put(encode_batch(time.time(), self.poses, self.references))  # type: ignore[union-attr]
            self.poses, self.references = {}, {}
        self._periods += 1
        if self._periods % READ_EVERY == 0:
            matching.read()

    def close(self) -> None:
        if self._matching is not None:
            self._matching.close()
            self._matching = None
