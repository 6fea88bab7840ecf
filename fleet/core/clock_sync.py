"""Fleet time: an NTP-like estimate of the fleet's clock from exchanges of four timestamps.

What is estimated is `fleet time − this process's monotonic clock`, so a step of the local wall
clock (chrony stepping it) cannot disturb the estimate; fleet time is read as `monotonic + offset`,
and the wall clock enters only where it is compared with fleet time (`Estimate.clock_offset_s`).

Each exchange gives an offset θ = ((t2 − t1) + (t3 − t4)) / 2 and a round trip
δ = (t4 − t1) − (t3 − t2). Whatever the split of δ between the two directions, the true offset
lies within θ ± δ/2: that interval, widened by the server's own uncertainty and by the largest
relative drift assumed (`max_drift_ppm`) times the time since the exchange, holds the truth.
The estimate is the centre of the intersection of those intervals (so the exchanges with the
smallest round trips decide: the clock filter), the uncertainty its half-width; the drift is the
slope b of a least-squares line θ(t) = a + b·t through the smallest-δ exchanges, and carries the
estimate forward between exchanges. The uncertainty is a bound, not a standard deviation: the
truth lies within ± uncertainty of the estimate as long as the relative drift stays below
`max_drift_ppm` and the servers state their own uncertainty honestly.
An asymmetric path (forward d1, back d2) biases θ by (d1 − d2)/2, which no four-timestamp method
can observe; it stays inside the bound because |d1 − d2|/2 ≤ δ/2.

Pure stdlib: the clock readings are passed in.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from functools import cached_property

DEFAULT_MAX_DRIFT_PPM = 200.0
"""Two crystals of ±100 ppm each: the largest relative drift the bound assumes."""


@dataclass(frozen=True)
class Exchange:
    """One question and answer: t1 and t4 on the asker's monotonic clock, t2 and t3 in fleet time.

    Its θ, δ and midpoint are worked out once (an exchange is read by every estimate while it is kept,
    some hundred times)."""

    t1_s: float
    t2_s: float
    t3_s: float
    t4_s: float
    source: str
    server_uncertainty_s: float = 0.0
    """How far the server's own fleet time may be from the fleet's (0 for the fleet's root)."""

    @cached_property
    def offset_s(self) -> float:
        """θ: fleet time minus the asker's monotonic clock, at the exchange."""
        return ((self.t2_s - self.t1_s) + (self.t3_s - self.t4_s)) / 2.0

    @cached_property
    def delay_s(self) -> float:
        """δ: the round trip, without the server's time between receiving and answering."""
        return (self.t4_s - self.t1_s) - (self.t3_s - self.t2_s)

    @cached_property
    def mid_s(self) -> float:
        """When the exchange happened, on the asker's monotonic clock."""
        return (self.t1_s + self.t4_s) / 2.0


@dataclass(frozen=True)
class Estimate:
    """Fleet time as this process knows it at `at_s` (monotonic)."""

    offset_s: float
    """Fleet time minus this process's monotonic clock."""
    uncertainty_s: float
    """Bound on |offset_s − true offset| (see the module's docstring for the assumptions)."""
    drift_ppm: float
    """How fast fleet time runs against the monotonic clock, in parts per million."""
    source: str
    """The server whose exchanges the estimate follows."""
    samples: int
    """Exchanges consistent with each other that bound the estimate."""
    at_s: float
    age_s: float
    """Time since the newest exchange used."""

    def fleet_time_s(self, mono_s: float) -> float:
        """Fleet time at the monotonic reading `mono_s` (near `at_s`)."""
        return mono_s + self.offset_s + self.drift_ppm * 1e-6 * (mono_s - self.at_s)

    def clock_offset_s(self, mono_s: float, wall_s: float) -> float:
        """How far the wall clock read at `wall_s` (at monotonic `mono_s`) is ahead of fleet time."""
        return wall_s - self.fleet_time_s(mono_s)


@dataclass(frozen=True)
class _Interval:
    lo: float
    hi: float

    def meet(self, other: _Interval) -> _Interval | None:
        lo, hi = max(self.lo, other.lo), min(self.hi, other.hi)
        return _Interval(lo, hi) if lo <= hi else None


class ClockSync:
    """A window of recent exchanges per server, and the estimate they bound.

    Exchanges of each server are kept apart: a server whose clock differs from the others' (a
    router restarted with its own clock) cannot pull the estimate towards it while the one
    followed still answers. The server followed changes only when it has been silent for
    `source_timeout_s`; the old server's exchanges keep bounding the estimate until they age out,
    so the estimate moves by at most its stated uncertainty when the source changes.
    """

    def __init__(
        self,
        window: int = 32,
        max_drift_ppm: float = DEFAULT_MAX_DRIFT_PPM,
        max_age_s: float = 120.0,
        source_timeout_s: float = 3.0,
        best_fraction: float = 0.5,
    ) -> None:
        if window < 1 or not 0.0 < best_fraction <= 1.0 or max_drift_ppm < 0.0 or max_age_s <= 0.0:
            raise ValueError("ClockSync needs window >= 1, 0 < best_fraction <= 1, max_drift_ppm >= 0, max_age_s > 0")
        self.window = window
        self.max_drift = max_drift_ppm * 1e-6
        self.max_age_s = max_age_s
        self.source_timeout_s = source_timeout_s
        self.best_fraction = best_fraction
        self._exchanges: dict[str, deque[Exchange]] = {}
        self._current: str | None = None
        self.rejected = 0

    @property
    def source(self) -> str | None:
        """The server followed (None before the first exchange)."""
        return self._current

    def reset(self) -> None:
        self._exchanges.clear()
        self._current = None

    def add(self, exchange: Exchange) -> bool:
        """Keep one exchange; False (and counted) for one no clock could produce."""
        e = exchange
        values = (e.t1_s, e.t2_s, e.t3_s, e.t4_s, e.server_uncertainty_s)
        if not all(math.isfinite(v) for v in values) or e.t4_s < e.t1_s or e.t3_s < e.t2_s:
            self.rejected += 1
            return False
        if e.server_uncertainty_s < 0.0 or e.delay_s < -max(1e-6, 2 * self.max_drift * (e.t4_s - e.t1_s)):
            self.rejected += 1
            return False
        self._exchanges.setdefault(e.source, deque(maxlen=self.window)).append(e)
        for source in list(self._exchanges):
            kept = self._exchanges[source]
            while kept and kept[0].t4_s < e.t4_s - self.max_age_s:
                kept.popleft()
            if not kept:
                del self._exchanges[source]
        current = self._exchanges.get(self._current) if self._current is not None else None
        if not current or current[-1].t4_s < e.t4_s - self.source_timeout_s:
            self._current = e.source
        return True

    def _interval(self, e: Exchange, at_s: float) -> _Interval:
        half = max(e.delay_s, 0.0) / 2.0 + e.server_uncertainty_s + self.max_drift * (abs(at_s - e.mid_s) + e.delay_s)
        return _Interval(e.offset_s - half, e.offset_s + half)

    def _consistent(self, source: str, at_s: float) -> tuple[_Interval, list[Exchange]] | None:
        """One server's exchanges, newest first, as long as they agree: an older exchange that
        contradicts the newer ones (the server's clock changed) ends the run."""
        bound: _Interval | None = None
        kept: list[Exchange] = []
        for e in reversed(self._exchanges.get(source, ())):
            if e.t4_s < at_s - self.max_age_s:
                break
            interval = self._interval(e, at_s)
            met = interval if bound is None else bound.meet(interval)
            if met is None:
                break
            bound = met
            kept.append(e)
        return None if bound is None else (bound, kept)

    def _drift(self, exchanges: list[Exchange]) -> float:
        """The slope of a least-squares line θ(t) = a + b·t through the smallest-δ exchanges."""
        best = sorted(exchanges, key=lambda e: e.delay_s)[: max(3, math.ceil(len(exchanges) * self.best_fraction))]
        if len(best) < 3:
            return 0.0
        t_ref, theta_ref = best[0].mid_s, best[0].offset_s
        ts = [e.mid_s - t_ref for e in best]
        ys = [e.offset_s - theta_ref for e in best]
        t_mean, y_mean = sum(ts) / len(ts), sum(ys) / len(ys)
        spread = sum((t - t_mean) ** 2 for t in ts)
        if spread <= 0.0:
            return 0.0
        slope = sum((t - t_mean) * (y - y_mean) for t, y in zip(ts, ys, strict=True)) / spread
        return min(max(slope, -self.max_drift), self.max_drift)

    def estimate(self, now_s: float) -> Estimate | None:
        """The estimate at monotonic time `now_s`, or None with no usable exchange."""
        if self._current is None:
            return None
        base = self._consistent(self._current, now_s)
        if base is None:
            return None
        bound, kept = base
        samples = len(kept)
        for source in self._exchanges:
            if source == self._current:
                continue
            other = self._consistent(source, now_s)
            met = None if other is None else bound.meet(other[0])
            if other is not None and met is not None:  # a server that disagrees does not bound it
                bound, samples = met, samples + len(other[1])
        return Estimate(
            offset_s=(bound.lo + bound.hi) / 2.0,
            uncertainty_s=(bound.hi - bound.lo) / 2.0,
            drift_ppm=self._drift(kept) * 1e6,
            source=self._current,
            samples=samples,
            at_s=now_s,
            age_s=max(0.0, now_s - kept[0].mid_s),
        )

    def fleet_time_s(self, now_s: float) -> float | None:
        """Fleet time at monotonic `now_s`, or None before any exchange."""
        estimate = self.estimate(now_s)
        return None if estimate is None else estimate.fleet_time_s(now_s)


class WallClockWatch:
    """Notices a step of the wall clock: `wall − monotonic` changing by more than a drift could."""

    def __init__(self, threshold_s: float = 0.01) -> None:
        self.threshold_s = threshold_s
        self._last: float | None = None

    def observe(self, mono_s: float, wall_s: float) -> float | None:
        """The step since the last observation (seconds, + forward), or None if there was none."""
        gap = wall_s - mono_s
        last, self._last = self._last, gap
        if last is None or abs(gap - last) <= self.threshold_s:
            return None
        return gap - last


# ----- which server a time server follows ---------------------------------------------------


@dataclass(frozen=True)
class ServerInfo:
    """What a time server says of itself in every answer.

    Fleet time comes in lineages: a root serves its own clock; a follower serves its estimate of
    its upstream's, and carries the root's id and the lineage's age on. Within a lineage strata
    only go down towards the root, so following never makes a loop.
    """

    server: str
    root: str
    stratum: int
    lineage_s: float
    """How long this lineage of fleet time has run."""
    uncertainty_s: float = 0.0


MAX_STRATUM = 15
"""The stratum of a server that serves no fleet time yet (starting, or changing lineage)."""

LINEAGE_MARGIN_S = 2.0
"""Two lineages whose ages differ by less than this are ranked by their roots' ids instead."""


def older_lineage(a: ServerInfo, b: ServerInfo) -> bool:
    """Whether `a`'s lineage outranks `b`'s: older by a margin, or about as old with a smaller root id."""
    if a.root == b.root:
        return False
    if abs(a.lineage_s - b.lineage_s) > LINEAGE_MARGIN_S:
        return a.lineage_s > b.lineage_s
    return a.root < b.root


def choose_upstream(own: ServerInfo, heard: list[ServerInfo]) -> ServerInfo | None:
    """The server `own` should follow among those it hears, or None (stay root, or hold over).

    A server follows the oldest lineage it hears (its own included) through that lineage's
    lowest stratum; in its own lineage, only a server closer to the root than itself.
    """
    others = [h for h in heard if h.server != own.server and h.root != own.server and h.stratum < MAX_STRATUM]
    best: ServerInfo | None = own if own.stratum < MAX_STRATUM else None  # a newcomer has no lineage
    for h in others:
        if best is None or older_lineage(h, best):
            best = h
    if best is None:
        return None
    if best.root == own.root:
        if own.stratum == 0:
            return None
        candidates = [h for h in others if h.root == own.root and h.stratum < own.stratum]
    else:
        candidates = [h for h in others if h.root == best.root]
    return min(candidates, key=lambda h: (h.stratum, h.uncertainty_s, h.server)) if candidates else None
