"""The cascade: a follower in its own process steps when the reference it builds on arrives.

The in-memory session delivers on the caller's thread, so an arrival's wake is seen at once;
the Pacer is driven on the real clock with short periods, bounds checked loosely.
"""

from __future__ import annotations

import threading
import time

from memory_bridge import MemoryBridge, VirtualClock
from memory_zenoh import MemoryZenoh

from fleet.config import FleetConfig, parse_config
from fleet.contract.keys import Keys
from fleet.contract.wire import Mission, Reference, Trace, decode, encode
from fleet.core.hierarchy import LEADER, Label
from fleet.runtime.agent import Agent
from fleet.runtime.pacing import WAKE_SLACK, Pacer

LEVEL_1 = Label(1, 0, 1)
LEVEL_2 = Label(2, 1, 1)


def chain() -> FleetConfig:
    """A leader, one robot under it and one under that."""
    return parse_config(
        """
[fleet]
name = "cascade"
rate_hz = 10.0

[leader]
path = "line"
speed_mps = 1.0

[[levels]]
children = 1
offsets = [[-2.0, 0.0]]
transform = { phi = 0.0, alpha = 1.0, beta = 1.0, gamma = 0.0 }

[[levels]]
children = 1
offsets = [[-2.0, 0.0]]
transform = { phi = 0.0, alpha = 1.0, beta = 1.0, gamma = 0.0 }

[bridge]
kind = "sim"
"""
    )


def reference(t: float) -> bytes:
    return encode(Reference(t=t, x=0.0, y=0.0, vx=1.0, vy=0.0, ax=0.0, ay=0.0, theta=0.0, v=1.0, omega=0.0))


def test_a_wake_begins_the_period_at_once_and_the_period_still_bounds_the_wait() -> None:
    stop, wake = threading.Event(), threading.Event()
    pacer = Pacer(0.2)
    begun: list[float] = []
    timer = threading.Timer(0.05, wake.set)
    started = time.monotonic()
    timer.start()
    try:
        for k, missed in enumerate(pacer.periods(stop, wake=wake)):
            begun.append(time.monotonic() - started)
            assert missed == 0
            if k == 2:
                break
    finally:
        timer.cancel()
    assert pacer.woken == 1
    assert begun[1] < 0.15, "woken 50 ms in, not at the 200 ms deadline"
    # No wake after it: the next period begins a period (and the slack) after the wake.
    gap = begun[2] - begun[1]
    assert (1.0 + WAKE_SLACK) * 0.2 - 0.02 < gap < (1.0 + WAKE_SLACK) * 0.2 + 0.3


def test_only_the_reference_built_on_wakes_the_loop_and_a_step_takes_what_came() -> None:
    config = chain()
    clock, network = VirtualClock(), MemoryZenoh()
    agent = Agent(config, LEVEL_2, network.session(), MemoryBridge(), clock, clock, trace=True)
    agent.link.wake_on_reference = True
    agent.declare()
    fleet, keys = network.session(), Keys(config.fleet.name)
    fleet.put(keys.mission, encode(Mission(t0=clock())))
    assert not agent.link.arrived.is_set()
    fleet.put(keys.reference(LEADER), reference(clock()))  # the grandparent: it only stands in
    assert not agent.link.arrived.is_set()
    fleet.put(keys.reference(LEVEL_1), reference(clock()))  # its parent: the one it builds on
    assert agent.link.arrived.is_set()
    clock.advance(0.01)
    agent.tick()
    assert not agent.link.arrived.is_set(), "what arrived before the step is not news for the next"
    assert agent.reference_source == config.hierarchy.by_label(LEVEL_1).number
    traces = [decode(Trace, p) for p in network.published(keys.trace(LEVEL_2))]
    assert len(traces) == 1
    parent = config.hierarchy.by_label(LEVEL_1).number
    assert traces[0].src == parent and traces[0].src_t == traces[0].src_rx == clock() - 0.01
    assert traces[0].t == clock()


def test_when_the_parent_is_stale_the_grandparents_reference_wakes_the_loop() -> None:
    config = chain()
    clock, network = VirtualClock(), MemoryZenoh()
    agent = Agent(config, LEVEL_2, network.session(), MemoryBridge(), clock, clock)
    agent.link.wake_on_reference = True
    agent.declare()
    fleet, keys = network.session(), Keys(config.fleet.name)
    fleet.put(keys.reference(LEADER), reference(clock()))
    agent.tick()  # no parent heard: it builds on the leader's
    assert agent.reference_source == 0
    fleet.put(keys.reference(LEVEL_1), reference(clock()))
    assert not agent.link.arrived.is_set()
    fleet.put(keys.reference(LEADER), reference(clock()))
    assert agent.link.arrived.is_set()
    agent.tick()
    assert agent.reference_source == config.hierarchy.by_label(LEVEL_1).number, "the parent again once heard"
    assert agent.counters.rejected == 0
    fleet.put(keys.reference(LEVEL_1), b"\xc1 not msgpack")
    fleet.put(keys.reference(LEVEL_1), encode(Mission(t0=clock())))
    agent.tick()
    assert agent.counters.rejected == 2, "bad payloads by callback are refused and counted as from a channel"
