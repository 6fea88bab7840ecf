"""Who is alive: one watcher of a fleet's liveliness tokens, for agents and tools alike.

zenoh delivers liveliness changes on its own thread (a SIGKILLed robot is seen leaving within
milliseconds, its router drops the token). The watcher keeps the set of robots whose token is
up behind a lock, remembers whether it changed since the caller last looked, and can pass each
change on to a callback (a recorder writes it, `fleet status` counts it).
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import zenoh

from fleet.contract.keys import Keys
from fleet.core.hierarchy import Label

OnChange = Callable[[Label, bool], None]
"""Called on zenoh's thread with the robot and whether its token came (True) or went."""


class LivelinessWatcher:
    """The robots of one fleet whose liveliness token is up, as zenoh reports them."""

    def __init__(self, session: zenoh.Session, keys: Keys, on_change: OnChange | None = None) -> None:
        self._keys = keys
        self._on_change = on_change
        self._lock = threading.Lock()
        self._alive: set[Label] = set()
        self._changed = False
        self._subscriber = session.liveliness().declare_subscriber(keys.every("alive"), self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        parsed = self._keys.parse(str(sample.key_expr))
        if parsed is None or parsed.label is None:
            return
        up = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            (self._alive.add if up else self._alive.discard)(parsed.label)
            self._changed = True
        if self._on_change is not None:
            self._on_change(parsed.label, up)

    def alive(self) -> frozenset[Label]:
        """The robots alive now."""
        with self._lock:
            return frozenset(self._alive)

    def is_alive(self, label: Label) -> bool:
        with self._lock:
            return label in self._alive

    def count(self, labels: list[Label] | None = None) -> int:
        """How many robots are alive (of `labels`, if given)."""
        with self._lock:
            return len(self._alive) if labels is None else sum(1 for label in labels if label in self._alive)

    def take_change(self) -> frozenset[Label] | None:
        """The robots alive now if anything changed since the last call, else None. Called every period: the
        flag is read first without the lock (a bool read whole; one set meanwhile is taken next period)."""
        if not self._changed:
            return None
        with self._lock:
            if not self._changed:
                return None
            self._changed = False
            return frozenset(self._alive)

    def undeclare(self) -> None:
        self._subscriber.undeclare()
