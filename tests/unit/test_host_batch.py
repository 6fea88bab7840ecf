"""The vectorised host against the per-agent one: the same commands and references for the same inputs."""

from __future__ import annotations

from dataclasses import replace

import pytest
from memory_bridge import MemoryBridge, VirtualClock
from memory_zenoh import MemoryZenoh

from fleet.config import FleetConfig, parse_config
from fleet.contract.keys import Keys
from fleet.contract.wire import Batch, FormationMsg, Reference, RobotState, Trace, decode, encode
from fleet.core.hierarchy import Label
from fleet.runtime.bridge_factory import make_bridge
from fleet.runtime.host import Host
from fleet.runtime.link import STATUS_PERIOD_S

PERIOD_S = 0.1
LATE_S = 0.03  # each pose is measured this long before the period (the extrapolation path)


def config(safety: str = "") -> FleetConfig:
    """A leader, two sub-leaders, two followers each: a world-frame level and a leader-frame one."""
    return parse_config(
        f"""
[fleet]
name = "mem"
rate_hz = 10.0

[leader]
path = "circle"
speed_mps = 1.0
radius_m = 10.0

[[levels]]
children = 2
offsets = [[0.0, 3.0], [0.0, -3.0]]
transform = {{ phi = 0.0, alpha = 1.0, beta = 1.0, gamma = 0.0 }}

[[levels]]
children = 2
offsets = [[-1.0, 1.0], [-1.0, -1.0]]
frame = "leader"
transform = {{ phi = 0.2, alpha = 1.0, beta = 1.0, gamma = 0.0 }}

[bridge]
kind = "sim"
{safety}
"""
    )


class Run:
    """One fleet on one in-memory network: hosts of the given groups of robots, per-agent or vectorised."""

    def __init__(self, cfg: FleetConfig, groups: list[list[Label]], vectorised: bool, observed: bool = True) -> None:
        self.config, self.clock, self.network = cfg, VirtualClock(), MemoryZenoh()
        if observed:  # the tests read every robot's references, as a viewer subscribed to them would
            self.network.observe(f"fleet/{cfg.fleet.name}/reference/**")
        self.bridges: dict[Label, MemoryBridge] = {}
        self.hosts = []
        for group in groups:
            bridges = [MemoryBridge() for _ in group]
            for label, bridge in zip(group, bridges, strict=True):
                bridge.place(self.clock(), *cfg.start_pose(cfg.hierarchy.by_label(label).number))
                self.bridges[label] = bridge
            session = self.network.session()
            self.hosts.append(
                Host(cfg, group, session, bridges, self.clock, monotonic=self.clock, vectorised=vectorised, trace=True)
            )
        for host in self.hosts:
            host.declare()

    def periods(self, count: int) -> None:
        for _ in range(count):
            self.clock.advance(PERIOD_S)
            for bridge in self.bridges.values():
                bridge.move_to(self.clock() - LATE_S)
                bridge.pose = replace(bridge.pose, t_s=self.clock() - LATE_S)  # type: ignore[arg-type]
            for host in self.hosts:
                host.tick()

    def command(self, level: int, message: FormationMsg) -> None:
        self.network.session().put(Keys("mem").formation(level), encode(message))

    def references(self, label: Label) -> list[Reference]:
        return [decode(Reference, p) for p in self.network.published(Keys("mem").reference(label))]


def compare(groups_of: list[list[int]], safety: str = "", periods: int = 40) -> tuple[Run, Run]:
    cfg = config(safety)
    labels = cfg.robot_labels()
    groups = [[labels[n] for n in group] for group in groups_of]
    runs = Run(cfg, groups, vectorised=False), Run(cfg, groups, vectorised=True)
    for run in runs:
        run.periods(periods // 2)
        start = run.clock() + 0.2
        run.command(2, FormationMsg(phi=0.6, alpha=1.3, beta=0.8, gamma=0.1, start=start, duration=1.0))
        run.periods(periods - periods // 2)
    per_agent, batched = runs
    for label in labels:
        expected, got = per_agent.bridges[label].commands, batched.bridges[label].commands
        assert len(got) == len(expected) == periods
        flat = [x for command in got for x in command]
        assert flat == pytest.approx([x for c in expected for x in c], abs=1e-9, rel=0.0), f"robot {label}'s commands"
        assert any(v != 0.0 for v, _ in got[5:]), f"robot {label} drove"
        ref_expected, ref_got = per_agent.references(label), batched.references(label)
        assert len(ref_got) == len(ref_expected) > 0
        for ref_a, ref_b in zip(ref_expected, ref_got, strict=True):
            assert ref_b.model_dump() == pytest.approx(ref_a.model_dump(), abs=1e-9, rel=0.0)
    for a, b in zip(per_agent.hosts, batched.hosts, strict=True):
        assert [x.state for x in b.agents] == [x.state for x in a.agents]
        assert all(x.state == RobotState.RUNNING for x in b.agents)
        assert [x.reference_source for x in b.agents] == [x.reference_source for x in a.agents]
        assert [x.control.last_error_m for x in b.agents] == pytest.approx([x.control.last_error_m for x in a.agents])
    return per_agent, batched


def test_a_vectorised_host_commands_what_the_per_agent_host_commands_for_the_whole_fleet() -> None:
    compare([list(range(7))])


def test_parents_in_another_host_are_heard_from_the_wire_with_the_same_results() -> None:
    compare([[0, 1, 2], [3, 4, 5, 6]])  # the level-2 robots' parents live in the first host


def test_the_same_results_with_the_safety_layer_on() -> None:
    compare([[0, 1], [2, 3, 4, 5, 6]], safety="[safety]\nenabled = true")


def test_inside_a_host_a_child_builds_on_its_parents_reference_of_the_same_period() -> None:
    cfg = config()
    labels = cfg.robot_labels()
    run = Run(cfg, [labels], vectorised=True)
    run.periods(5)
    keys = Keys("mem")
    for label in labels[3:]:  # level 2: two hops below the leader, no period of delay for either
        last = decode(Trace, run.network.published(keys.trace(label))[-1])
        assert last.src >= 1 and last.src_t == run.clock() == last.t == last.src_rx
    # Every reference still goes on the wire, once a period each.
    assert all(len(run.references(label)) == 5 for label in labels)


def test_a_vectorised_hosts_sim_vehicles_move_as_each_robots_own_sim_bridge_would() -> None:
    cfg = config()
    labels = cfg.robot_labels()
    positions = []
    for vectorised in (False, True):
        clock, network = VirtualClock(), MemoryZenoh()
        bridges = [make_bridge(cfg, label, clock) for label in labels]
        for bridge in bridges:
            bridge.start()
        host = Host(cfg, labels, network.session(), bridges, clock, monotonic=clock, vectorised=vectorised)
        assert (host.sim_fleet is not None) == vectorised
        host.declare()
        for _ in range(30):
            clock.advance(PERIOD_S)
            host.tick()
        assert all(agent.state == RobotState.RUNNING for agent in host.agents)
        poses = [agent.bridge.latest_pose() for agent in host.agents]
        positions.append([(p.x_m, p.y_m, p.theta_rad) for p in poses if p is not None])
        host.close()
        if host.sim_fleet is not None:
            assert not host.sim_fleet.v_cmd_mps.any(), "closing the host stopped every sim vehicle"
    per_agent, batched = positions
    assert [x for p in batched for x in p] == pytest.approx([x for p in per_agent for x in p], abs=1e-9, rel=0.0)
    assert per_agent[3] != pytest.approx((*cfg.start_pose(3),)), "the robots moved"


def test_a_vectorised_host_hears_each_key_once_and_asks_for_a_missed_start_once() -> None:
    """One subscriber per key and one liveliness watcher for the whole host (not one per robot per key),
    and a host that comes up after the fleet set off learns the start by one query for all its robots."""
    cfg = config()
    labels = cfg.robot_labels()
    run = Run(cfg, [labels[:3], labels[3:]], vectorised=True)
    run.periods(3)
    leader = run.hosts[0].agents[0]
    assert leader.mission_t0 is not None, "every token was up: the leader set off"
    assert all(agent.mission_t0 == leader.mission_t0 for host in run.hosts for agent in host.agents)
    network = run.network
    asked: list[str] = []
    late_session = network.session()
    real_get = late_session.get

    def get(selector: str, *args: object, **options: object) -> None:
        asked.append(str(selector))
        real_get(selector, *args, **options)  # type: ignore[arg-type]

    late_session.get = get  # type: ignore[method-assign]
    subscribers, watchers = len(network.subscribers), len(network.liveliness_subscribers)
    bridges = [MemoryBridge() for _ in labels[3:]]
    for label, bridge in zip(labels[3:], bridges, strict=True):
        bridge.place(run.clock(), *cfg.start_pose(cfg.hierarchy.by_label(label).number))
    late = Host(cfg, labels[3:], late_session, bridges, run.clock, monotonic=run.clock)
    late.declare()
    # The formation and the mission, and the references of robots 0, 1 and 2 (its robots' ancestors).
    assert len(network.subscribers) - subscribers == 5
    assert len(network.liveliness_subscribers) - watchers == 1
    assert [s for s in asked if s.endswith("/mission")] == [Keys("mem").mission], "one query for four robots"
    assert all(agent.mission_t0 is None for agent in late.agents)
    run.hosts[0].tick()  # the leader answers
    late.tick()
    assert all(agent.mission_t0 == leader.mission_t0 for agent in late.agents), "each robot heard the start"
    late.close()
    assert len(network.subscribers) == subscribers and len(network.liveliness_subscribers) == watchers


@pytest.mark.parametrize("vectorised", [False, True], ids=["per-agent", "vectorised"])
def test_only_the_references_someone_subscribes_to_go_on_the_wire(vectorised: bool) -> None:
    cfg = config()
    labels = cfg.robot_labels()
    run = Run(cfg, [labels[:3], labels[3:]], vectorised, observed=False)
    run.periods(20)
    put = {str(label): len(run.references(label)) for label in labels}
    # The leader and the sub-leaders: the level-2 robots of the other host build on them (and stand by on the leader).
    assert [put[str(label)] for label in labels[:3]] == [20, 20, 20], put
    # Level 2, nobody's parent, watched by nobody: put only until each one's first status read the matching status.
    assert all(put[str(label)] <= STATUS_PERIOD_S / PERIOD_S + 1 for label in labels[3:]), put
    for label in labels:
        assert any(v != 0.0 for v, _ in run.bridges[label].commands[5:]), f"robot {label} drove"
    assert all(agent.state == RobotState.RUNNING for host in run.hosts for agent in host.agents)


@pytest.mark.parametrize("vectorised", [False, True], ids=["per-agent", "vectorised"])
def test_a_watcher_of_the_batches_gets_every_robots_pose_and_reference_and_leaves_put_none_of_their_own(
    vectorised: bool,
) -> None:
    cfg = config()
    labels = cfg.robot_labels()
    keys = Keys("mem")
    groups = [labels[:3], labels[3:]]
    run = Run(cfg, groups, vectorised, observed=False)
    run.periods(10)
    assert run.network.published(keys.every_batch) == []  # nobody watching: no batch is put
    run.network.observe(keys.every_batch)  # a recorder comes
    before = {str(label): len(run.references(label)) for label in labels[3:]}
    run.periods(10)
    for group in groups:
        batches = [decode(Batch, p) for p in run.network.published(keys.batch(group[0]))]
        assert len(batches) == 10, "one batch a period from each host"  # the very next period's on
        for batch in batches:
            assert set(batch.pose) == set(batch.reference) == {label.key() for label in group}
    # What a batch holds is what was put on the robot's own key, byte for byte.
    last_pose = run.network.published(keys.pose(labels[4]))[-1]
    assert decode(Batch, run.network.published(keys.batch(labels[3]))[-1]).pose[labels[4].key()] == last_pose
    # A leaf nobody subscribes to on its own key still puts no reference there: the batch carries it.
    assert {str(label): len(run.references(label)) for label in labels[3:]} == before
