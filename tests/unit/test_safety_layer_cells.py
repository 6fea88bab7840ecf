"""Neighbours by spatial cell: each robot's pose again under its cell, each process hearing the cells round it."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from loopback_ports import free_tcp_port
from memory_bridge import MemoryBridge, VirtualClock
from memory_zenoh import MemoryZenoh
from small_fleet import small_fleet_toml

from fleet.config import ConfigError, parse_config
from fleet.contract.keys import Keys
from fleet.contract.wire import Pose, Teleop, encode, encode_batch
from fleet.core.hierarchy import LEADER, Label
from fleet.observe.record import record_fleet
from fleet.observe.recording_reader import read_recording
from fleet.runtime.agent import Agent
from fleet.runtime.link import Counters
from fleet.runtime.safety_layer import CELL_HYSTERESIS, Neighbourhood, cell_size_m, cover_m

MEM = small_fleet_toml()
T0 = 1.8e9
FOLLOWER, OTHER = Label(1, 0, 1), Label(1, 0, 2)
KEYS = Keys("mem")


def pose(t: float, x: float, y: float, v: float = 0.0) -> bytes:
    return encode(Pose(t=t, x=x, y=y, theta=0.0, v=v, omega=0.0))


def hood_on(network: MemoryZenoh, extra: str = "") -> Neighbourhood:
    hood = Neighbourhood(parse_config(MEM + extra), Counters())
    hood.declare(network.session())  # type: ignore[arg-type]
    return hood


def subscribed(network: MemoryZenoh) -> set[str]:
    return {str(s.key_expr) for s in network.subscribers if "/cell/" in str(s.key_expr)}


def test_the_cell_size_covers_the_sensing_radius_and_the_reach_of_a_stale_pose() -> None:
    config = parse_config(MEM)
    # 3 m sensing, two robots at 2 m/s closing over 0.5 s stale + 0.5 s for a new cell: 7 m, and the hysteresis.
    assert cover_m(config) == pytest.approx(7.0)
    assert cell_size_m(config) == pytest.approx(7.0 / (1.0 - CELL_HYSTERESIS))
    assert cell_size_m(parse_config(MEM + "[safety]\ncell_m = 4.0\n")) == 4.0
    for bad, field in [("cell_m = 0.0", "safety.cell_m"), ("cell_m = 0.5", "cell_m")]:
        with pytest.raises(ConfigError, match=field):
            parse_config(MEM + f"[safety]\n{bad}\n", "x.toml")


def test_a_robot_hears_the_three_by_three_cells_round_it_and_nothing_from_far_away() -> None:
    network = MemoryZenoh()
    hood = hood_on(network)
    hood.around(1, 1.0, 1.0, T0)
    assert hood.cells.keys() == {(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)}
    assert subscribed(network) == {KEYS.every_in_cell(i, j) for i, j in hood.cells}
    fleet = network.session()
    rng = np.random.default_rng(3)
    for number, label in enumerate(parse_config(MEM).hierarchy.robots):
        if number != 1:
            far = rng.uniform(30.0, 60.0, 2)  # beyond every cell heard
            fleet.put(KEYS.cell(label.label, *hood.cell_of(*far)), pose(T0, *far))
    hood.refresh(T0)
    assert hood.unpacked == 0, "poses from far cells are not even delivered"
    fleet.put(KEYS.cell(OTHER, *hood.cell_of(2.0, 1.0)), pose(T0, 2.0, 1.0))
    hood.refresh(T0)
    neighbours, _ = hood.around(1, 1.0, 1.0, T0)
    assert neighbours[:, :2].tolist() == [[2.0, 1.0]]


def test_moving_changes_the_cells_heard_subscribing_first_and_with_hysteresis() -> None:
    network = MemoryZenoh()
    hood = hood_on(network)
    cell, h = hood.cell_m, hood.hysteresis_m
    before = set(hood.cells)
    seen_gap = False
    for x in np.linspace(0.5 * cell, 3.5 * cell, 200):  # three borders crossed
        old = set(hood.cells)
        hood.around(1, float(x), 0.5 * cell, T0)
        new = set(hood.cells)
        needed = {c for c in new if c not in old}
        seen_gap |= bool(needed) and not (old - new)
        assert subscribed(network) == {KEYS.every_in_cell(i, j) for i, j in new}
        assert len(new) <= 16
    assert seen_gap or before == set(), "new cells come before old ones go"
    hood.around(1, 2.0 * cell + 0.5 * h, 0.5 * cell, T0)
    hood.around(1, 2.0 * cell - 0.5 * h, 0.5 * cell, T0)  # over a border: cell 0 is needed
    settled = set(hood.cells)
    assert min(i for i, _ in settled) == 0
    for x in (2.0 * cell - 0.5 * h, 2.0 * cell + 0.5 * h) * 5:  # dithering round a border moves nothing
        hood.around(1, x, 0.5 * cell, T0)
        assert set(hood.cells) == settled


def test_the_pose_copy_is_the_same_bytes_and_changes_cell_a_hysteresis_late() -> None:
    network = MemoryZenoh()
    hood = hood_on(network)
    cell, h = hood.cell_m, hood.hysteresis_m
    payload = pose(T0, cell - 0.1, 1.0)
    hood.share(1, payload, cell - 0.1, 1.0)
    assert network.published(KEYS.cell(FOLLOWER, 0, 0)) == [payload]
    hood.share(1, payload, cell + 0.5 * h, 1.0)  # over the border, within the hysteresis: still cell (0, 0)
    assert len(network.published(KEYS.cell(FOLLOWER, 0, 0))) == 2
    hood.share(1, payload, cell + 1.5 * h, 1.0)
    assert network.published(KEYS.cell(FOLLOWER, 1, 0)) == [payload]
    hood.share(1, payload, cell - 0.5 * h, 1.0)  # back within the hysteresis of (1, 0): it stays there
    assert len(network.published(KEYS.cell(FOLLOWER, 1, 0))) == 2
    assert len(network.published(KEYS.every_cell)) == 4, "one copy a pose"


def test_a_robot_that_moved_away_is_forgotten_and_one_that_died_near_stays_an_obstacle() -> None:
    network = MemoryZenoh()
    hood = hood_on(network)
    fleet = network.session()
    cell = hood.cell_m
    hood.around(1, 0.5 * cell, 0.5 * cell, T0)
    for k in range(40):  # robot 2 drives away at 2 m/s, out of every cell heard
        t, x = T0 + 0.1 * k, 1.0 * cell + 0.2 * k * cell / 10
        fleet.put(KEYS.cell(OTHER, *hood.cell_of(x, 0.5 * cell)), pose(t, x, 0.5 * cell, v=2.0))
        fleet.put(KEYS.cell(LEADER, 0, 0), pose(t, 0.7 * cell, 0.5 * cell))  # the leader sits still, near
        hood.refresh(t)
        hood.around(1, 0.5 * cell, 0.5 * cell, t)
    assert set(hood.known) == {0}, "robot 2 left: forgotten, no ghost where it was last heard"
    now = T0 + 4.0 + 1.0  # the leader's poses stop: it went stale inside the cells heard
    hood.refresh(now)
    _, obstacles = hood.around(1, 0.5 * cell, 0.5 * cell, now)
    assert obstacles[:, :2].tolist() == [[0.7 * cell, 0.5 * cell]] and hood.silent == {0}
    hood.around(1, 10.0 * cell, 0.5 * cell, now)  # this process's robot goes far away and comes back
    hood.refresh(now + 0.5)
    hood.around(1, 0.5 * cell, 0.5 * cell, now + 0.5)
    hood.refresh(now + 1.0)
    _, obstacles = hood.around(1, 0.5 * cell, 0.5 * cell, now + 1.0)
    assert obstacles[:, :2].tolist() == [[0.7 * cell, 0.5 * cell]], "a silent robot is kept"


def test_with_access_control_poses_go_by_cell_too() -> None:
    """The router lets a robot put its own cell copies (fleet.runtime.zenoh_session), so a secured fleet's
    processes hear by cell like an open one's."""
    network = MemoryZenoh()
    hood = hood_on(network, '[security]\nacl = true\nusrpwd = true\ndir = "keys"\n')
    hood.share(1, pose(T0, 0.0, 0.0), 0.0, 0.0)
    hood.around(1, 0.0, 0.0, T0)
    assert network.published(KEYS.cell(FOLLOWER, 0, 0)) == [pose(T0, 0.0, 0.0)]
    assert subscribed(network) == {KEYS.every_in_cell(i, j) for i, j in hood.cells}
    network.session().put(KEYS.cell(OTHER, 0, 0), pose(T0, 1.0, 0.0))
    hood.refresh(T0)
    assert 2 in hood.known


def agent_on(network: MemoryZenoh, label: Label, extra: str, x: float, y: float) -> tuple[Agent, MemoryBridge]:
    clock = VirtualClock(T0)
    bridge = MemoryBridge()
    agent = Agent(parse_config(MEM + extra), label, network.session(), bridge, clock)  # type: ignore[arg-type]
    agent.declare()
    bridge.place(T0, x, y, 0.0)
    return agent, bridge


def test_agents_publish_their_cell_copy_and_hear_each_other_by_it() -> None:
    network = MemoryZenoh()
    follower, _ = agent_on(network, FOLLOWER, "", 0.0, 2.0)
    other, _ = agent_on(network, OTHER, "", 0.0, 0.0)  # 2 m away
    for agent in (follower, other):
        agent.control.measure()
    [copy] = network.published(KEYS.cell(FOLLOWER, *follower.neighbourhood.cell_of(0.0, 2.0)))
    assert copy == network.published(KEYS.pose(FOLLOWER))[-1]
    for agent in (follower, other):
        agent.control.measure()
    follower.neighbourhood.refresh(T0)
    neighbours, _ = follower.neighbourhood.around(1, 0.0, 2.0, T0)
    assert neighbours[:, :2].tolist() == [[0.0, 0.0]]


def test_an_external_leaders_teleop_passes_the_safety_filter() -> None:
    external = '[leader]\npath = "external"\nradius_m = 1.0\n'
    config = MEM.replace('[leader]\npath = "line"\nspeed_mps = 1.0\n', external)
    network = MemoryZenoh()
    clock = VirtualClock(T0)
    bridge = MemoryBridge()
    agent = Agent(parse_config(config), LEADER, network.session(), bridge, clock)  # type: ignore[arg-type]
    agent.declare()
    bridge.place(T0, 0.0, 0.0, 0.0)
    fleet = network.session()
    for _ in range(30):  # driven full ahead at a robot standing 1.5 m in front
        clock.advance(0.1)
        bridge.move_to(clock())
        now = clock()
        fleet.put(KEYS.teleop(LEADER), encode(Teleop(t=now, v=2.0, omega=0.0)))
        fleet.put(KEYS.cell(OTHER, *agent.neighbourhood.cell_of(1.5, 0.0)), pose(now, 1.5, 0.0))
        agent.tick()
        p = bridge.pose
        assert p is not None and np.hypot(p.x_m - 1.5, p.y_m) >= 0.5
    assert any(command != (2.0, 0.0) for command in bridge.commands), "the filter changed the driver's command"


def test_the_recorder_keeps_each_pose_once_not_its_cell_copy(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    with zenoh.open(conf) as router:
        config = parse_config(MEM + f'[zenoh]\nrouter = "{endpoint}"\n')
        stop = threading.Event()
        path = tmp_path / "run.mcap"
        recorder = threading.Thread(target=record_fleet, args=(config, path, stop))
        recorder.start()
        try:
            deadline = time.monotonic() + 10.0
            payload = pose(T0, 1.0, 2.0)
            while time.monotonic() < deadline and not path.exists():
                time.sleep(0.05)
            time.sleep(1.0)  # the recorder's subscriber is declared
            for _ in range(5):
                router.put(KEYS.batch(FOLLOWER), encode_batch(T0, {FOLLOWER.key(): payload}, {}))  # as its agent
                router.put(KEYS.cell(FOLLOWER, 0, 0), payload)
                time.sleep(0.05)
        finally:
            stop.set()
            recorder.join(timeout=10.0)
        assert not recorder.is_alive()
    topics = read_recording(path).topics()
    assert KEYS.pose(FOLLOWER) in topics
    assert not any("/cell/" in topic for topic in topics)


def test_zenoh_matches_cell_wildcards_as_meant() -> None:
    key = KEYS.cell(FOLLOWER, -3, 4)
    assert zenoh.KeyExpr(KEYS.every_in_cell(-3, 4)).intersects(zenoh.KeyExpr(key))
    assert not zenoh.KeyExpr(KEYS.every_in_cell(3, 4)).intersects(zenoh.KeyExpr(key))
    assert not zenoh.KeyExpr(KEYS.every("pose")).intersects(zenoh.KeyExpr(key))
