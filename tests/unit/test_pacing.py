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
