"""A time client computes its estimate once per exchange and carries it forward, its bound widened;
it asks less often while every server answers, and at its steady period again when one does not."""

from __future__ import annotations

from typing import Any

import pytest
from memory_zenoh import MemoryZenoh

from fleet.contract.keys import Keys
from fleet.contract.time_wire import TimeReply
from fleet.contract.wire import encode
from fleet.runtime.fleet_time import ESTIMATE_REUSE_S, TimeClient

OFFSET_S = 1.7e9


class Clock:
    def __init__(self) -> None:
        self.now_s = 100.0

    def __call__(self) -> float:
        return self.now_s


def scene(servers: tuple[str, ...] = ("r",), silent: set[str] | None = None) -> tuple[Clock, TimeClient]:
    """A client and root time servers on an in-memory network, those in `silent` not answering; a
    round trip takes no time."""
    clock, network = Clock(), MemoryZenoh()
    keys = Keys("t")
    silent = set() if silent is None else silent

    def answerer(name: str) -> Any:
        def answer(query: Any) -> None:
            with query:
                if name in silent:
                    return
                t = OFFSET_S + clock.now_s
                reply = TimeReply(
                    t1=clock.now_s, t2=t, t3=t, server=name, root=name, stratum=0, lineage_s=10.0, uncertainty_s=0.0
                )
                query.reply(keys.time, encode(reply))

        return answer

    for name in servers:
        network.session().declare_queryable(keys.time, answerer(name))
    return clock, TimeClient(network.session(), keys, monotonic=clock, wall=lambda: OFFSET_S + clock.now_s)


def test_an_estimate_is_carried_forward_with_a_wider_bound_until_the_next_exchange() -> None:
    clock, client = scene()
    for _ in range(4):
        client.ask()
        clock.now_s += 0.5
    first = client.estimate()
    assert first is not None
    clock.now_s += 0.3
    carried = client.estimate()
    fresh = client.sync.estimate(clock.now_s)
    assert carried is not None and fresh is not None
    assert carried.offset_s == first.offset_s and carried.drift_ppm == first.drift_ppm
    assert carried.uncertainty_s == pytest.approx(first.uncertainty_s + 2.0 * client.sync.max_drift * 0.3, rel=1e-9)
    assert carried.uncertainty_s >= fresh.uncertainty_s, "never a tighter bound than a fresh estimate's"
    assert abs(carried.fleet_time_s(clock.now_s) - fresh.fleet_time_s(clock.now_s)) <= carried.uncertainty_s
    assert carried.age_s == pytest.approx(first.age_s + 0.3, rel=1e-9)
    # An exchange, or a reading past the reuse bound, computes it afresh.
    client.ask()
    assert client.estimate() == client.sync.estimate(clock.now_s)
    clock.now_s += ESTIMATE_REUSE_S + 0.1
    assert client.estimate() == client.sync.estimate(clock.now_s)
    client.reset()
    assert client.estimate() is None


def test_a_client_backs_off_while_every_server_answers_and_asks_at_its_period_when_one_falls_silent() -> None:
    silent: set[str] = set()
    clock, client = scene(("a", "b"), silent)

    def questions(count: int) -> list[float]:
        """The waits after each of `count` questions, as the client's thread would wait them."""
        waits = []
        for _ in range(count):
            client.ask()
            wait_s = client.next_interval()
            waits.append(wait_s)
            clock.now_s += wait_s
        return waits

    fast, steady = client.fast_count, client.period_s
    assert questions(fast - 1) == [client.fast_period_s] * (fast - 1)
    assert questions(5) == [steady, 2 * steady, client.max_period_s, client.max_period_s, client.max_period_s]
    silent.add("b")  # one of the two goes quiet: the client is back at its period at once, and stays
    assert questions(3) == [steady, steady, steady]
    estimate = client.estimate()
    assert estimate is not None and estimate.uncertainty_s < 1e-3
    clock.now_s += 5.0  # b not heard for longer than HEARD_RECENTLY_S: gone, the client backs off again
    assert questions(3) == [2 * steady, client.max_period_s, client.max_period_s]
    silent.add("a")  # nobody answers
    assert questions(2) == [steady, steady]
