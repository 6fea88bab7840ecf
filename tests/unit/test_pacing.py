import threading
import time

from fleet.runtime.pacing import Pacer


def test_periods_end_after_the_duration_and_count_what_an_overrun_missed() -> None:
    stop = threading.Event()
    missed = []
    started = time.monotonic()
    for k, skipped in enumerate(Pacer(0.02).periods(stop, duration_s=0.5)):
        missed.append(skipped)
        if k == 3:
            time.sleep(0.1)  # overrun: about four periods go by
    assert 0.45 < time.monotonic() - started < 1.5
    assert missed[0] == 0 and sum(missed) >= 4
    assert len(missed) + sum(missed) <= 27  # the periods are on absolute deadlines: no drift


def test_stop_ends_the_periods_at_once() -> None:
    stop = threading.Event()
    stop.set()
    assert list(Pacer(0.02).periods(stop)) == []


def test_a_period_come_late_begins_at_once_and_only_whole_overruns_are_missed() -> None:
    stop = threading.Event()
    pacer = Pacer(0.2)
    started = time.monotonic()
    time.sleep(0.3)  # the first deadline (0.2 s) passed by half a period
    before = time.monotonic()
    assert pacer.wait(stop) == 0  # late, not missed
    assert time.monotonic() - before < 0.08  # and at once, not at the next deadline 0.1 s on
    assert pacer.late == 1
    pacer.wait(stop)  # the grid is kept: the next deadline is 0.4 s from the start
    assert time.monotonic() - started >= 0.4 - 1e-3
    time.sleep(0.44)  # past 0.6 s and 0.8 s, before 1.0 s: one period overrun wholly, the next one late
    assert pacer.wait(stop) == 1
    assert pacer.late == 2
