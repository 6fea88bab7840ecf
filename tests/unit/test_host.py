"""A host of several agents on one in-memory session, stepped period by period on virtual time."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from memory_bridge import MemoryBridge, VirtualClock
from memory_zenoh import MemoryZenoh
from test_agent import FLEET_EPOCH_S, PERIOD_S, FixedSource, config

from fleet.contract.keys import Keys
from fleet.contract.wire import Mission, Reference, RobotState, Status, Trace, decode
from fleet.runtime.bridge_factory import make_bridge
from fleet.runtime.fleet_time import FleetTime
from fleet.runtime.host import Host


def hosted_fleet(
    trace: bool = False, time_source: FixedSource | None = None
) -> tuple[Host, list[MemoryBridge], MemoryZenoh, VirtualClock]:
    """Every robot of the config in one host on virtual time; with `time_source`, on fleet time from it."""
    cfg = config()
    clock, network = VirtualClock(), MemoryZenoh()
    network.observe(f"fleet/{cfg.fleet.name}/reference/**")  # the tests read every robot's references
    labels = cfg.robot_labels()
    bridges = [MemoryBridge() for _ in labels]
    for number, bridge in enumerate(bridges):
        bridge.place(clock(), *cfg.start_pose(number))
    if time_source is None:
        host = Host(cfg, labels, network.session(), bridges, clock, trace=trace, monotonic=clock)
    else:
        fleet_time = FleetTime(0.1, wall=lambda: clock() + FLEET_EPOCH_S, monotonic=clock, source=time_source)
        host = Host(
            cfg, labels, network.session(), bridges, fleet_time, trace=trace, monotonic=clock, fleet_time=fleet_time
        )
    return host, bridges, network, clock


def run_periods(host: Host, bridges: list[MemoryBridge], clock: VirtualClock, periods: int) -> None:
    for _ in range(periods):
        clock.advance(PERIOD_S)
        for bridge in bridges:
            bridge.move_to(clock())
        host.tick()


def test_a_host_steps_every_agent_and_its_robots_hear_each_other_through_the_session() -> None:
    host, bridges, network, clock = hosted_fleet()
    keys, start_s = Keys("mem"), clock()
    host.declare()
    run_periods(host, bridges, clock, 20)
    agents = host.agents
    leader, *followers = agents
    # Every robot's token is on the one session: the leader saw them all and set off at once.
    assert [decode(Mission, p).t0 for p in network.published(keys.mission)] == [leader.mission_t0]
    assert all(agent.mission_t0 == leader.mission_t0 for agent in followers)
    first_status_s = []
    for agent, bridge in zip(agents, bridges, strict=True):
        assert agent.counters.periods == 20
        assert len(bridge.commands) == 20
        assert agent.state == RobotState.RUNNING
        statuses = [decode(Status, p) for p in network.published(keys.status(agent.label))]
        assert 3 <= len(statuses) <= 4 and statuses[-1].state == "running"  # at most every 0.5 s, over 2 s
        first_status_s.append(statuses[0].t - start_s)
    # Statuses are spread over their period, a third of it apart (rounded up to the next period).
    assert first_status_s == pytest.approx([0.1, 0.2, 0.4])
    for agent in followers:
        assert agent.reference_source == 0, "each follower built its reference on the leader's"
        assert agent.source.latest[0].t == pytest.approx(clock()), "heard this very period (the leader steps first)"
    # The followers keep their slots 2 m either side of the leader.
    ys = [decode(Reference, network.published(keys.reference(a.label))[-1]).y for a in agents]
    assert ys[1] - ys[0] == pytest.approx(2.0) and ys[0] - ys[2] == pytest.approx(2.0)


def test_a_hosts_missed_periods_are_counted_by_each_robot_and_close_stops_them_all() -> None:
    host, bridges, network, clock = hosted_fleet()
    host.declare()
    run_periods(host, bridges, clock, 2)
    clock.advance(3 * PERIOD_S)
    host.tick(missed=2)
    assert [a.counters.missed_periods for a in host.agents] == [2, 2, 2]
    assert len(network.tokens) == 3
    host.close()
    assert all(bridge.stopped for bridge in bridges)
    assert network.tokens == [], "every robot's liveliness token is gone"
    keys = Keys("mem")
    for label in config().robot_labels():
        assert decode(Status, network.published(keys.status(label))[-1]).state == "stopped"


def test_a_tracing_host_says_which_reference_each_step_used() -> None:
    host, bridges, network, clock = hosted_fleet(trace=True)
    keys = Keys("mem")
    host.declare()
    run_periods(host, bridges, clock, 3)
    leader_trace = [decode(Trace, p) for p in network.published(keys.trace(config().robot_labels()[0]))]
    follower_trace = [decode(Trace, p) for p in network.published(keys.trace(config().robot_labels()[1]))]
    assert len(leader_trace) == 3 and all(t.src == -1 for t in leader_trace), "the leader follows its own path"
    last = follower_trace[-1]
    assert last.src == 0 and last.t == clock() and last.src_t == pytest.approx(clock())
    assert last.src_rx == clock(), "the arrival of the leader's reference, seen by the host's own subscriber"


def test_a_tracing_host_without_fleet_time_holds_its_robots_and_still_traces_them() -> None:
    """Every robot starts without fleet time: the host holds them still and its traces stay valid (a trace of a
    held robot once carried cmd = 0, which the Trace model refuses, and the host died at its first period)."""
    source = FixedSource()
    host, bridges, network, clock = hosted_fleet(trace=True, time_source=source)
    labels = config().robot_labels()
    host.declare()
    run_periods(host, bridges, clock, 3)
    assert all(agent.state == RobotState.NO_TIME for agent in host.agents)
    assert all(c == (0.0, 0.0) for bridge in bridges for c in bridge.commands)
    keys = Keys("mem")
    for label in labels:
        traces = [decode(Trace, p) for p in network.published(keys.trace(label))]
        assert len(traces) == 3 and all(t.cmd >= t.t for t in traces), (label, traces)
    source.set(FLEET_EPOCH_S, 0.001)  # fleet time arrives: the robots take their references again
    run_periods(host, bridges, clock, 3)
    assert all(agent.state != RobotState.NO_TIME for agent in host.agents)


def test_a_restarted_hosts_sim_vehicles_start_where_the_last_host_left_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Under `fleet launch` a host keeps its vectorised vehicles' poses on disk (one file for the host);
    one started again (restarts > 0) puts them there, not at the config's start."""
    monkeypatch.chdir(tmp_path)  # out/sim-state/ goes here
    cfg = config()
    labels = cfg.robot_labels()
    clock, network = VirtualClock(), MemoryZenoh()

    def host(restarts: int) -> Host:
        bridges = [make_bridge(cfg, label, clock) for label in labels]
        return Host(cfg, labels, network.session(), bridges, clock, monotonic=clock, restarts=restarts, kept=True)

    first = host(0)
    first.declare()
    for _ in range(30):
        clock.advance(PERIOD_S)
        first.tick()
    assert first.sim_fleet is not None
    driven = first.sim_fleet.pose_rows()[:, 1:4].copy()
    assert np.linalg.norm(driven[:, :2] - [cfg.start_pose(n)[:2] for n in range(len(labels))], axis=1).min() > 1.0
    first.close()
    again = host(1)
    again.declare()
    assert again.sim_fleet is not None
    np.testing.assert_allclose(again.sim_fleet.pose_rows()[:, 1:4], driven, atol=1.0 * PERIOD_S)
    again.close()
    fresh = Host(
        cfg,
        labels,
        network.session(),
        [make_bridge(cfg, label, clock) for label in labels],
        clock,
        monotonic=clock,
        kept=True,
    )
    fresh.declare()
    assert fresh.sim_fleet is not None, "not a restart: the config's start"
    np.testing.assert_allclose(fresh.sim_fleet.pose_rows()[:, 1:3], [cfg.start_pose(n)[:2] for n in range(len(labels))])
    fresh.close()
