"""The control loop's clock: periods on absolute deadlines, missed ones counted, never drifting.

A period whose deadline has passed when the loop comes to wait for it (a step that overran, or a
loop woken late by a busy machine) begins at once: it is late, not missed. Only the periods an
overrun passed wholly are missed and skipped, and the deadlines stay on their grid. Skipping a
period late by a fraction of one would lose a step for a delay the next step makes good: with 103
agent processes on 2 cores, nine in ten periods that had been counted missed were late by less
than one period (docs/benchmarks.md).

A loop may also be woken early (`wake`): a follower steps as soon as the reference it builds on
arrives, not up to a period later, so a command cascades down the hierarchy in the time of its
transport. Its period stays the bound: without a wake the loop steps on its deadlines as before.
And its rate stays about the rate: a loop keeps at most BURST_STEPS steps in hand, earns one
(and RATE_MARGIN) a period, and a wake with none in hand waits (at most a period) for the next.
Without that cap a follower whose references arrive unevenly steps on each arrival and on each
deadline between them: 1.27 times its rate behind an emulated link of 100 ± 30 ms (1.10 with it).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Protocol

WAKE_SLACK = 0.25
"""After an early step the next deadline is a period and this fraction of one later: the next
reference normally comes a period after the last, and a deadline just before it would step twice."""
BURST_STEPS = 2.0
"""The steps a woken loop may take ahead of its rate: references that come together after a delay
are stepped on at once, but not much more often than the rate over time."""
RATE_MARGIN = 0.1
"""Steps come back into hand this much faster than the rate: a loop that spent its steps (a burst
of late references) and then hears one reference a period, just after each of its steps, would
otherwise hold every arrival for most of a period for good; with the margin it is back to
stepping on arrival within some ten periods. Over time it steps at most this much above its rate."""


class Wake:
    """A loop's wake, set from another thread (a reference's callback on zenoh's thread): an Event's
    set / wait / clear / is_set on one bare lock, held while not set.

    An Event waits on a Condition: a fresh lock per wait and a list of waiters, some twenty bytecodes
    and three lock operations on each side per period; here `set` is one release and `wait` one
    acquire. A `wait` that returns True has consumed the wake (it is clear again), and a second `set`
    before the `wait` adds nothing, as with an Event cleared after its wait."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._lock.acquire()

    def set(self) -> None:
        try:
            self._lock.release()
        except RuntimeError:  # already set
            pass

    def wait(self, timeout_s: float) -> bool:
        """Until set (True, and clear again) or `timeout_s` has passed (False)."""
        return self._lock.acquire(timeout=max(0.0, timeout_s))

    def clear(self) -> None:
        self._lock.acquire(blocking=False)

    def is_set(self) -> bool:
        return not self._lock.locked()


class WakeLike(Protocol):
    """What the Pacer needs of a wake: a `Wake`, or a `threading.Event`."""

    def wait(self, timeout: float, /) -> bool: ...

    def clear(self) -> None: ...


class Pacer:
    """Wait for the next period boundary; a period come late begins at once, one overrun wholly is skipped."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._next = time.monotonic()
        self._in_hand = BURST_STEPS
        """Steps the loop may take now without going over its rate (at most BURST_STEPS)."""
        self._counted_s = self._next
        self.woken = 0
        """Periods begun early, by a wake."""
        self.held_s = 0.0
        """How long wakes waited for the rate, in all."""
        self.late = 0
        """Periods begun after their deadline (at once, when the loop came to wait for them)."""

    def wait(self, stop: threading.Event, wake: WakeLike | None = None) -> int:
        """Sleep until the next period (or until `stop`, or `wake` is set: then the period begins at
        once, or as soon as the rate allows, and the deadlines are laid from then); returns how many
        periods were missed. A period whose deadline has passed begins at once, without waiting."""
        self._next += self.period_s
        delay = self._next - time.monotonic()
        missed = 0
        if delay < 0.0:  # late: this period begins now; those passed wholly are missed
            missed = int(-delay / self.period_s)
            self._next += missed * self.period_s
            self.late += 1
            if wake is not None:
                wake.clear()  # what woke it, if anything did, is stepped on now
        elif wake is None:
            stop.wait(delay)
        elif wake.wait(delay) and not stop.is_set():  # `stop` is looked at by the caller within a period
            wake.clear()
            early_s = (1.0 - self._count(time.monotonic())) * self.period_s / (1.0 + RATE_MARGIN)
            if early_s > 0.0:  # no step in hand: the wake waits for the rate (what woke it is kept)
                stop.wait(early_s)
                self.held_s += early_s
            self._next = time.monotonic() + WAKE_SLACK * self.period_s
            self.woken += 1
        if wake is not None:  # only a woken loop can step faster than its rate
            self._in_hand = self._count(time.monotonic()) - 1.0
        return missed

    def _count(self, now_s: float) -> float:
        """The steps in hand at `now_s`: 1 + RATE_MARGIN more for every period since they were last counted."""
        earned = (1.0 + RATE_MARGIN) * (now_s - self._counted_s) / self.period_s
        self._in_hand = min(BURST_STEPS, self._in_hand + earned)
        self._counted_s = now_s
        return self._in_hand

    def periods(
        self, stop: threading.Event, duration_s: float | None = None, wake: WakeLike | None = None
    ) -> Iterator[int]:
        """Yield once per period, with how many periods were missed before it, until `stop` is
        set or `duration_s` has passed; a period begins early when `wake` is set."""
        started = time.monotonic()
        missed = 0
        while not stop.is_set():
            if duration_s is not None and time.monotonic() - started >= duration_s:
                return
            yield missed
            missed = self.wait(stop, wake)
