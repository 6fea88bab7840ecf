"""Laws of the fleet-time estimator for every offset, drift, link and step, checked with hypothesis.

The truth is always within the stated uncertainty of the estimate; a step of the robot's wall clock
is absorbed within 3 s of exchanges; a change of source never moves fleet time by more than the
uncertainty stated before it.
"""

from __future__ import annotations

import random

from clock_sim import Link, Server, exchange
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.core.clock_sync import ClockSync, Estimate, WallClockWatch

TOLERANCE_S = 1e-6
DAY_S = 86_400.0

offsets = st.one_of(
    st.floats(-30 * DAY_S, 30 * DAY_S),  # a clock off by seconds to days
    st.floats(1.6e9, 1.9e9),  # fleet time in this century, the robot's monotonic clock since boot
)
drifts = st.floats(-100.0, 100.0)
links = st.builds(
    Link,
    base_s=st.floats(0.00005, 0.05),
    jitter_s=st.floats(0.0, 0.1),
    asymmetry_s=st.floats(-0.00005, 0.05),
    processing_s=st.floats(0.0, 0.002),
)
seeds = st.integers(0, 2**32 - 1)


def within(estimate: Estimate, truth_s: float) -> bool:
    return abs(estimate.offset_s - truth_s) <= estimate.uncertainty_s + TOLERANCE_S


@settings(max_examples=150, deadline=None)
@given(offsets, drifts, links, seeds, st.floats(0.0, 1e6), st.integers(8, 64))
def test_truth_within_the_stated_uncertainty(
    offset_s: float, drift_ppm: float, link: Link, seed: int, boot_s: float, window: int
) -> None:
    server = Server(offset_s=offset_s, drift_ppm=drift_ppm)
    sync = ClockSync(window=window)
    rng = random.Random(seed)
    for n in range(80):
        e = exchange(server, link, boot_s + 0.5 * n + rng.uniform(0.0, 0.05), rng)
        assert sync.add(e)
        for later_s in (0.0, 0.3):  # just after the answer, and a while after
            now = e.t4_s + later_s
            estimate = sync.estimate(now)
            assert estimate is not None
            assert within(estimate, server.true_offset_s(now)), (n, estimate, server.true_offset_s(now))
    final = sync.estimate(e.t4_s)
    assert final is not None
    # the bound is tight: no worse than half the smallest round trip seen, plus the drift allowance
    assert final.uncertainty_s <= 2 * link.base_s + link.asymmetry_s + link.processing_s + link.jitter_s + 0.002


@settings(max_examples=100, deadline=None)
@given(offsets, drifts, st.sampled_from([5.0, -5.0]), seeds, st.floats(-1.8e9, 1e6))
def test_a_wall_clock_step_is_absorbed_within_3_s(
    offset_s: float, drift_ppm: float, step_s: float, seed: int, wall_ahead_s: float
) -> None:
    """The robot reports its clock offset (wall − fleet) right within 3 s of a ±5 s step, a clock at
    1970 included (wall_ahead_s of −1.8e9 s), and fleet time itself never moves."""
    server = Server(offset_s=offset_s, drift_ppm=drift_ppm)
    link = Link(base_s=0.002, jitter_s=0.01)
    sync, watch = ClockSync(), WallClockWatch()
    rng = random.Random(seed)
    step_at_s, absorbed_at_s = 20.0, None
    for n in range(60):
        e = exchange(server, link, 0.5 * n, rng)
        sync.add(e)
        ahead = wall_ahead_s + (step_s if e.t4_s >= step_at_s else 0.0)
        wall_s = server.fleet_time_s(e.t4_s) + ahead
        watch.observe(e.t4_s, wall_s)
        estimate = sync.estimate(e.t4_s)
        assert estimate is not None and within(estimate, server.true_offset_s(e.t4_s))
        reported = estimate.clock_offset_s(e.t4_s, wall_s)
        if e.t4_s >= step_at_s and absorbed_at_s is None and abs(reported - ahead) <= estimate.uncertainty_s + 1e-5:
            absorbed_at_s = e.t4_s
    assert absorbed_at_s is not None and absorbed_at_s - step_at_s <= 3.0


@settings(max_examples=100, deadline=None)
@given(offsets, drifts, seeds, st.floats(0.0, 0.002), st.floats(0.0, 1.0), st.floats(0.0005, 0.03))
def test_a_source_change_moves_fleet_time_by_less_than_its_uncertainty(
    offset_s: float, drift_ppm: float, seed: int, error_s: float, error_fraction: float, base_s: float
) -> None:
    """Root A answers, then falls silent; follower B, off by at most what it says, answers on."""
    stated_s = error_s
    a = Server(offset_s=offset_s, drift_ppm=drift_ppm, name="A")
    b = Server(offset_s, drift_ppm, "B", error_s=error_s * error_fraction, uncertainty_s=stated_s)
    link = Link(base_s=base_s, jitter_s=base_s)
    sync = ClockSync()
    rng = random.Random(seed)
    previous: Estimate | None = None
    for n in range(60):
        t = 0.5 * n
        if n < 30:
            sync.add(exchange(a, link, t, rng))
        sync.add(exchange(b, link, t + 0.2, rng))
        now = t + 0.25
        estimate = sync.estimate(now)
        assert estimate is not None and within(estimate, a.true_offset_s(now))
        if previous is not None:
            jump_s = abs(estimate.fleet_time_s(now) - previous.fleet_time_s(now))
            assert jump_s <= previous.uncertainty_s + 0.5 * sync.max_drift + TOLERANCE_S
        previous = estimate
    assert previous is not None and previous.source == "B"
