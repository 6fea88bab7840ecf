"""Whether anyone subscribes to a publisher's key: zenoh's matching status, kept as a flag.

A listener on zenoh's own thread (no Python thread of its own) sets the flag when the first
subscriber comes or the last one goes; it tells changes only, so `read` asks zenoh for the status
itself, at the owner's pace, for the case of nobody there from the start. A change told while
reading wins over what was read.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import zenoh


class Heard:
    """`heard`: whether someone subscribes to `publisher`'s key; True until zenoh has said otherwise."""

    def __init__(self, publisher: zenoh.Publisher, on_change: Callable[[bool], None] | None = None) -> None:
        """`on_change(heard)`: told of each change too, on zenoh's thread (it must only set a flag)."""
        self._publisher = publisher
        self._on_change = on_change
        self.heard = True
        self._events = 0
        callback = zenoh.handlers.Callback(self._on_matching, indirect=False)
        self._listener: Any = publisher.declare_matching_listener(callback)

    def _on_matching(self, status: zenoh.MatchingStatus) -> None:
        self._events += 1
        self.heard = status.matching
        if self._on_change is not None:
            self._on_change(status.matching)

    def read(self) -> bool:
        """Ask zenoh for the status (the listener says nothing when nobody was there from the start)."""
        events = self._events
        # The stub says bool; zenoh 1.10 returns a MatchingStatus (test_memory_zenoh holds it to that).
        heard = self._publisher.matching_status.matching  # type: ignore[attr-defined]
        if events == self._events and heard != self.heard:
            self.heard = heard
            if self._on_change is not None:
                self._on_change(heard)
        return self.heard

    def close(self) -> None:
        if self._listener is not None:
            self._listener.undeclare()
            self._listener = None
