"""One agent driven period by period on virtual time, over the in-memory zenoh and bridge.

Each test plays the rest of the fleet by hand on another session of the same network: it
publishes the references, missions, commands, teleops and liveliness tokens an agent would hear,
and reads what the agent says back.
"""

from __future__ import annotations

import itertools
import logging
import math
from pathlib import Path

import pytest
from memory_bridge import MemoryBridge, VirtualClock
from memory_zenoh import MemorySession, MemoryZenoh

from fleet.config import FleetConfig, parse_config
from fleet.contract.keys import Keys
from fleet.contract.wire import (
    SCHEDULE_LEAD_S,
    FormationMsg,
    Mission,
    Reference,
    RobotState,
    Status,
    Teleop,
    decode,
    encode,
)
from fleet.core.clock_sync import Estimate
from fleet.core.hierarchy import LEADER, Label
from fleet.runtime.agent import STATUS_PERIOD_S, Agent
from fleet.runtime.fleet_time import FleetTime

FOLLOWER = Label(1, 0, 1)
PERIOD_S = 0.1


def config(leader: str = 'path = "circle"', fleet: str = "", extra: str = "") -> FleetConfig:
    """Three robots: a leader and two followers 2 m to its left and right."""
    return parse_config(
        f"""
[fleet]
name = "mem"
rate_hz = 10.0
{fleet}

[leader]
{leader}
speed_mps = 1.0
radius_m = 10.0

[[levels]]
children = 2
offsets = [[0.0, 2.0], [0.0, -2.0]]
transform = {{ phi = 0.0, alpha = 1.0, beta = 1.0, gamma = 0.0 }}

[bridge]
kind = "sim"
{extra}
"""
    )


class Scene:
    """One agent under test, and a second session from which the test plays everyone else."""

    def __init__(self, cfg: FleetConfig, label: Label, observed: bool = True) -> None:
        self.config = cfg
        self.clock = VirtualClock()
        self.network = MemoryZenoh()
        if observed:  # the test reads every robot's references, as a viewer subscribed to them would
            self.network.observe(f"fleet/{cfg.fleet.name}/reference/**")
        self.bridge = MemoryBridge()
        self.agent = Agent(cfg, label, self.network.session(), self.bridge, self.clock, self.clock)
        self.fleet: MemorySession = self.network.session()
        self.keys = Keys(cfg.fleet.name)

    @property
    def now(self) -> float:
        return self.clock()

    def period(self) -> None:
        """One control period later: the vehicle moves along its command, then the agent ticks."""
        self.clock.advance(PERIOD_S)
        if self.bridge.pose is not None:
            self.bridge.move_to(self.now)
        self.agent.tick()

    def publish_leader_reference(self, x_m: float = 0.0, y_m: float = 0.0, v_mps: float = 1.0) -> None:
        """The leader's virtual leader at now, heading along +x."""
        message = Reference(t=self.now, x=x_m, y=y_m, vx=v_mps, vy=0.0, ax=0.0, ay=0.0, theta=0.0, v=v_mps, omega=0.0)
        self.fleet.put(self.keys.reference(LEADER), encode(message))

    def published(self, key: str) -> list[bytes]:
        return self.network.published(key)

    def references(self, label: Label) -> list[Reference]:
        return [decode(Reference, p) for p in self.published(self.keys.reference(label))]

    def statuses(self, label: Label) -> list[Status]:
        return [decode(Status, p) for p in self.published(self.keys.status(label))]


def follower_scene(observed: bool = True) -> Scene:
    scene = Scene(config(), FOLLOWER, observed)
    scene.agent.declare()
    scene.fleet.put(scene.keys.mission, encode(Mission(t0=scene.now)))
    scene.bridge.place(scene.now, 0.0, 2.0, 0.0)
    return scene


def test_a_follower_with_a_fresh_reference_tracks_it_and_publishes_its_own() -> None:
    scene = follower_scene()
    t0 = scene.now
    for _ in range(5):
        scene.publish_leader_reference(x_m=scene.now - t0)
        scene.period()
    agent = scene.agent
    assert agent.state == RobotState.RUNNING
    assert agent.reference_source == 0  # its own reference robot, the leader
    assert len(scene.bridge.commands) == 5
    v, _ = scene.bridge.commands[-1]
    assert v == pytest.approx(1.0, abs=0.2), "it drives along with its leader"
    own = scene.references(FOLLOWER)
    assert len(own) == 5
    assert own[-1].t == scene.now
    assert own[-1].y == pytest.approx(2.0) and own[-1].v == pytest.approx(1.0), "its slot: 2 m left of the leader"
    assert agent.counters.periods == 5 and agent.counters.stale_periods == 0


def test_a_stale_reference_stops_the_robot_and_fresh_data_starts_it_again(caplog: pytest.LogCaptureFixture) -> None:
    scene = follower_scene()
    scene.publish_leader_reference()
    scene.period()
    assert scene.agent.state == RobotState.RUNNING
    caplog.set_level(logging.INFO)
    periods = 6  # 0.6 s without a word from the leader: past stale_after_s = 0.5 s
    for _ in range(periods):
        scene.period()
    assert scene.agent.state == RobotState.STALE
    assert scene.bridge.last_command == (0.0, 0.0)
    assert scene.agent.counters.stale_periods >= 1
    assert "stale: stopping the robot" in caplog.text
    assert scene.statuses(FOLLOWER)[-1].state == "stale"
    scene.publish_leader_reference(x_m=1.0)
    scene.period()
    assert scene.agent.state == RobotState.RUNNING
    assert scene.bridge.last_command is not None and scene.bridge.last_command[0] > 0.5


def test_a_reference_nobody_subscribes_to_is_not_put_until_someone_does() -> None:
    scene = follower_scene(observed=False)
    t0 = scene.now
    for _ in range(30):
        scene.publish_leader_reference(x_m=scene.now - t0)
        scene.period()
    before = len(scene.references(FOLLOWER))
    assert before == 1, "put once: in the first period, before its first status read the matching status"
    poses = len(scene.published(scene.keys.pose(FOLLOWER)))
    viewer = scene.network.session().declare_subscriber(scene.keys.reference(FOLLOWER), lambda _sample: None)
    for _ in range(3):
        scene.publish_leader_reference(x_m=scene.now - t0)
        scene.period()
    heard = scene.references(FOLLOWER)[before:]
    assert [r.t for r in heard] == pytest.approx([t0 + PERIOD_S * n for n in (31, 32, 33)]), "every period, at once"
    assert len(scene.published(scene.keys.pose(FOLLOWER))) == poses + 3, "its pose goes out every period regardless"
    viewer.undeclare()
    scene.period()
    assert len(scene.references(FOLLOWER)) == before + 3, "and none once the last subscriber has gone"
    assert scene.agent.state == RobotState.RUNNING


def test_a_rejected_formation_command_is_counted_and_changes_nothing() -> None:
    scene = follower_scene()
    keys, start = scene.keys, scene.now + 1.0
    # Bounded on the wire but no pseudo-rigid transform (alpha*beta <= gamma^2), then not msgpack.
    sheared = FormationMsg(phi=0.0, alpha=1.0, beta=1.0, gamma=2.0, start=start, duration=1.0)
    scene.fleet.put(keys.formation(1), encode(sheared))
    scene.fleet.put(keys.formation(1), b"\xc1 not msgpack")
    scene.fleet.put(
        keys.formation(7), encode(FormationMsg(phi=0.0, alpha=1.0, beta=2.0, gamma=0.0, start=start, duration=0.0))
    )
    scene.publish_leader_reference()
    scene.period()
    agent = scene.agent
    assert agent.counters.rejected == 3
    assert agent.formation.timeline(1).commands == ()
    assert agent.state == RobotState.RUNNING
    assert scene.references(FOLLOWER)[-1].y == pytest.approx(2.0), "the slot is the config's"
    # A good command is taken, and every agent answers for it.
    stretch = FormationMsg(phi=0.0, alpha=1.0, beta=2.0, gamma=0.0, start=scene.now, duration=0.0)
    scene.fleet.put(keys.formation(1), encode(stretch))
    scene.publish_leader_reference()
    scene.period()
    assert agent.counters.rejected == 3
    assert [c.target.beta for c in agent.formation.timeline(1).commands] == [2.0]
    assert scene.references(FOLLOWER)[-1].y == pytest.approx(4.0), "beta = 2 stretches the slot's sideways offset"
    # Its status says how many it refused (statuses go out every STATUS_PERIOD_S).
    asked = scene.now
    for _ in range(round(STATUS_PERIOD_S / PERIOD_S) + 1):
        scene.publish_leader_reference()
        scene.period()
    status = scene.statuses(FOLLOWER)[-1]
    assert status.t > asked and status.rejected == 3 and status.state == "running"


def test_teleop_drives_an_external_leader_and_a_stale_teleop_stops_it() -> None:
    scene = Scene(config(leader='path = "external"'), LEADER)
    scene.agent.declare()
    scene.bridge.place(scene.now, 5.0, 1.0, 0.0)
    teleop_key = scene.keys.teleop(LEADER)
    for _ in range(5):
        scene.fleet.put(teleop_key, encode(Teleop(t=scene.now, v=0.8, omega=0.1)))
        scene.period()
    agent = scene.agent
    assert agent.state == RobotState.EXTERNAL and agent.detail == ""
    assert scene.bridge.last_command == (0.8, 0.1)
    reference = scene.references(LEADER)[-1]
    pose = scene.bridge.pose
    assert pose is not None and reference.x == pytest.approx(pose.x_m) and reference.y == pytest.approx(pose.y_m)
    assert reference.x > 5.2, "the fleet's reference is the leader's own motion"
    assert reference.v == pytest.approx(0.8)
    for _ in range(6):  # the driver is silent for 0.6 s
        scene.period()
    assert scene.bridge.last_command == (0.0, 0.0)
    assert agent.state == RobotState.EXTERNAL and agent.detail == "no driver"


def test_the_leader_waits_for_every_robot_then_sets_off_and_says_so() -> None:
    scene = Scene(config(extra="[[schedule]]\nat_s = 3.0\nlevel = 1\ntransform = { beta = 2.0 }"), LEADER)
    scene.agent.declare()
    scene.bridge.place(scene.now, 0.0, 0.0, 0.0)
    for _ in range(5):
        scene.period()
    assert scene.agent.mission_t0 is None and scene.published(scene.keys.mission) == []
    tokens = [scene.fleet.liveliness().declare_token(scene.keys.alive(label)) for label in (FOLLOWER, Label(1, 0, 2))]
    scene.period()
    t0 = scene.now
    assert scene.agent.mission_t0 == t0
    assert [decode(Mission, p).t0 for p in scene.published(scene.keys.mission)] == [t0]
    assert scene.agent.state == RobotState.RUNNING
    # A robot that comes up later asks for the mission, and the leader answers.
    late = Agent(scene.config, Label(1, 0, 2), scene.network.session(), MemoryBridge(), scene.clock, scene.clock)
    late.declare()
    scene.period()
    late.step(scene.now)
    assert late.mission_t0 == t0
    # The schedule: its command is published SCHEDULE_LEAD_S before it starts.
    command_key = scene.keys.formation(1)
    while scene.now < t0 + 3.0 - SCHEDULE_LEAD_S - PERIOD_S / 2:
        assert scene.published(command_key) == []
        scene.period()
    scene.period()
    (command,) = [decode(FormationMsg, p) for p in scene.published(command_key)]
    assert command.beta == 2.0 and command.start == pytest.approx(t0 + 3.0)
    assert len(tokens) == 2


def test_the_leader_sets_off_without_the_missing_after_its_timeout(caplog: pytest.LogCaptureFixture) -> None:
    scene = Scene(config(fleet="start_timeout_s = 1.0"), LEADER)
    scene.agent.declare()
    scene.bridge.place(scene.now, 0.0, 0.0, 0.0)
    caplog.set_level(logging.INFO)
    for _ in range(9):
        scene.period()
    assert scene.agent.mission_t0 is None
    scene.period()
    scene.period()
    assert scene.agent.mission_t0 is not None
    assert "setting off after 1 s without 1/0/1, 1/0/2" in caplog.text


def test_the_leader_does_not_set_off_while_its_own_token_is_out_of_its_sight(caplog: pytest.LogCaptureFixture) -> None:
    """Its session without a router (on an overloaded machine, its lease gone): a start announced
    then reaches no one, and it would drive off alone."""
    scene = Scene(config(fleet="start_timeout_s = 1.0"), LEADER)
    scene.agent.declare()
    scene.bridge.place(scene.now, 0.0, 0.0, 0.0)
    scene.agent.link._token.undeclare()  # as its own view has it when the session is down
    for _ in range(20):
        scene.period()
    assert scene.agent.mission_t0 is None
    assert "not setting off: this robot's own token is not in sight" in caplog.text
    scene.agent.link._token = scene.network.session().liveliness().declare_token(scene.keys.alive(LEADER))
    scene.period()
    assert scene.agent.mission_t0 is not None, "back in sight, past its timeout: it sets off without the missing"


def test_the_leader_pauses_while_no_robot_is_in_sight_and_carries_on_after() -> None:
    scene = Scene(config(), LEADER)
    scene.agent.declare()
    scene.bridge.place(scene.now, 0.0, 0.0, 0.0)
    tokens = [scene.fleet.liveliness().declare_token(scene.keys.alive(label)) for label in (FOLLOWER, Label(1, 0, 2))]
    for _ in range(10):
        scene.period()
    assert scene.agent.state == RobotState.RUNNING
    moving = scene.references(LEADER)
    assert moving[-1].x - moving[-5].x > 0.3, "the path runs"
    for token in tokens:  # the fleet drops out of sight (its router gone, say)
        token.undeclare()
    for _ in range(10):
        scene.period()
    assert scene.agent.state == RobotState.PAUSED
    held = scene.references(LEADER)[-9:]
    assert {(r.x, r.y) for r in held} == {(held[0].x, held[0].y)} and held[-1].v == 0.0
    scene.fleet.liveliness().declare_token(scene.keys.alive(FOLLOWER))
    scene.period()
    assert scene.agent.state == RobotState.RUNNING
    resumed = scene.references(LEADER)[-1]
    assert resumed.v == pytest.approx(1.0)
    # The path carries on from where it stopped: 1 s of pause is not 1 s of path skipped.
    assert (resumed.x, resumed.y) == pytest.approx((held[-1].x, held[-1].y))
    scene.period()
    assert scene.references(LEADER)[-1].x - resumed.x == pytest.approx(PERIOD_S, abs=0.01)


def test_a_restarted_leader_carries_on_its_path_from_where_the_last_one_was(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Under `fleet launch` the leader keeps its place on its path on disk: restarted 10 s after a 3 s
    pause and its own death, it carries on from that place, not from now − t0 (its robots stood still)."""
    monkeypatch.chdir(tmp_path)  # out/mission-state/ goes here
    cfg = config()
    scene = Scene(cfg, LEADER)
    scene.agent = Agent(cfg, LEADER, scene.network.session(), scene.bridge, scene.clock, scene.clock, kept=True)
    scene.agent.declare()
    scene.bridge.place(scene.now, 0.0, 0.0, 0.0)
    followers = (FOLLOWER, Label(1, 0, 2))
    tokens = [scene.fleet.liveliness().declare_token(scene.keys.alive(label)) for label in followers]
    for _ in range(20):
        scene.period()
    t0 = scene.agent.mission_t0
    assert t0 is not None and scene.agent.state == RobotState.RUNNING
    for token in tokens:  # 3 s with no robot in sight: the leader's path pauses
        token.undeclare()
    for _ in range(30):
        scene.period()
    assert scene.agent.state == RobotState.PAUSED
    tokens = [scene.fleet.liveliness().declare_token(scene.keys.alive(label)) for label in followers]
    for _ in range(10):
        scene.period()
    last = scene.references(LEADER)[-1]
    scene.agent.close()  # the leader dies; 10 s pass, and a robot that knows t0 answers the new one
    scene.clock.advance(10.0)
    follower = Agent(cfg, FOLLOWER, scene.network.session(), MemoryBridge(), scene.clock, scene.clock)
    follower.declare()
    scene.fleet.put(scene.keys.mission, encode(Mission(t0=t0)))
    follower.step(scene.now)
    scene.bridge = MemoryBridge()  # the vehicle where it stopped
    scene.bridge.place(scene.now, last.x, last.y, last.theta)
    restarted = Agent(
        cfg, LEADER, scene.network.session(), scene.bridge, scene.clock, scene.clock, restarts=1, kept=True
    )
    scene.agent = restarted
    restarted.declare()
    for _ in range(5):
        scene.period()
        follower.step(scene.now)
    assert restarted.mission_t0 == t0, "the fleet's t0, not a new start"
    again = [r for r in scene.references(LEADER) if r.t > last.t]
    assert again, "the restarted leader leads"
    jumps = [math.hypot(r.x - last.x, r.y - last.y) for r in again]
    assert max(jumps) < 1.0 * 6 * PERIOD_S, f"each reference a few periods on from the last one's: {jumps}"
    back = again[-1]
    forgetful = cfg.leader.build().at(scene.now - t0)  # a leader that forgot its pauses and its absence
    assert math.hypot(back.x - forgetful.x_m, back.y - forgetful.y_m) > 5.0
    assert len(tokens) == 2


# ----- fleet time --------------------------------------------------------------------------------
class FixedSource:
    """A fleet time source stating `offset_s` (fleet − monotonic) within `uncertainty_s`, or nothing."""

    def __init__(self) -> None:
        self.value: Estimate | None = None

    def set(self, offset_s: float, uncertainty_s: float) -> None:
        self.value = Estimate(offset_s, uncertainty_s, 0.0, "router", 8, 0.0, 0.0)

    def estimate(self) -> Estimate | None:
        return self.value


FLEET_EPOCH_S = 1.7e9  # fleet time − the virtual monotonic clock
AHEAD_S = 120.0  # the robot's wall clock against fleet time


def timed_scene() -> tuple[Scene, FixedSource]:
    """A follower whose clock is fleet time from `FixedSource`, its wall clock 120 s ahead."""
    source = FixedSource()
    scene = Scene(config(), FOLLOWER)
    clock = scene.clock
    fleet_time = FleetTime(0.1, wall=lambda: clock() + FLEET_EPOCH_S + AHEAD_S, monotonic=clock, source=source)
    scene.agent = Agent(scene.config, FOLLOWER, scene.network.session(), scene.bridge, fleet_time, clock, fleet_time)
    scene.agent.declare()
    scene.bridge.place(clock(), 0.0, 2.0, 0.0)
    return scene, source


def test_a_robot_without_fleet_time_holds_still_publishes_only_its_status_and_says_why() -> None:
    scene, _ = timed_scene()
    for _ in range(6):
        scene.period()
    assert scene.agent.state == RobotState.NO_TIME
    assert scene.bridge.commands and all(c == (0.0, 0.0) for c in scene.bridge.commands)
    assert scene.references(FOLLOWER) == []
    assert scene.published(scene.keys.pose(FOLLOWER)) == []
    status = scene.statuses(FOLLOWER)[-1]
    assert status.state == "no-time" and "no fleet time" in status.detail


def test_with_fleet_time_a_robot_stamps_the_wire_in_it_and_reports_its_clock_offset() -> None:
    scene, source = timed_scene()
    scene.period()
    source.set(FLEET_EPOCH_S, 0.002)
    fleet_now = lambda: scene.clock() + FLEET_EPOCH_S  # noqa: E731
    scene.fleet.put(scene.keys.mission, encode(Mission(t0=fleet_now())))
    for _ in range(8):
        message = Reference(t=fleet_now(), x=0.0, y=0.0, vx=1.0, vy=0.0, ax=0.0, ay=0.0, theta=0.0, v=1.0, omega=0.0)
        scene.fleet.put(scene.keys.reference(LEADER), encode(message))
        scene.period()
    assert scene.agent.state == RobotState.RUNNING, scene.agent.detail
    assert scene.references(FOLLOWER)[-1].t == pytest.approx(fleet_now(), abs=1e-9)
    status = scene.statuses(FOLLOWER)[-1]
    assert status.clock_offset_s == pytest.approx(AHEAD_S, abs=1e-6)
    assert status.clock_uncertainty_s == pytest.approx(0.002)


def test_fleet_time_looser_than_the_bound_holds_the_robot_still() -> None:
    scene, source = timed_scene()
    source.set(FLEET_EPOCH_S, 0.5)
    for _ in range(6):
        scene.period()
    assert scene.agent.state == RobotState.NO_TIME
    status = scene.statuses(FOLLOWER)[-1]
    assert "500 ms > 100 ms" in status.detail
    assert status.clock_uncertainty_s == pytest.approx(0.5)


def test_the_formation_sync_backs_off_while_nothing_changes_and_starts_again_when_a_robot_comes() -> None:
    scene = Scene(config(), FOLLOWER)
    asked: list[float] = []
    scene.fleet.declare_queryable(scene.keys.every_formation, lambda query: asked.append(scene.now))
    scene.agent.declare()

    def gaps_over(seconds: float) -> list[float]:
        start = len(asked)
        for _ in range(round(seconds / PERIOD_S)):
            scene.period()
        times = asked[start - 1 :] if start else asked
        return [round(b - a, 1) for a, b in itertools.pairwise(times)]

    assert len(asked) == 1, "asked once when it came up"
    # Its own token's appearance is a change too: from there 3 s, then doubling up to SYNC_MAX_PERIOD_S
    # (each a period late at most: the sync goes out in the first period after it is due).
    gaps = gaps_over(3 + 3 + 6 + 12 + 24 + 24 + 1)
    assert gaps == pytest.approx([3.0, 3.0, 6.0, 12.0, 24.0, 24.0], abs=PERIOD_S + 1e-9)
    token = scene.fleet.liveliness().declare_token(scene.keys.alive(Label(1, 0, 2)))  # a robot comes
    scene.period()
    came = scene.now
    for _ in range(round(3.5 / PERIOD_S)):
        scene.period()
    assert came < asked[-1] <= came + 3.0 + PERIOD_S, "asked again within SYNC_PERIOD_S of the change"
    token.undeclare()


def test_a_leader_restarted_mid_run_learns_the_running_mission_instead_of_announcing_one() -> None:
    """The fleet set off before this leader started (it was restarted): a robot that knows the start
    answers its question, and it carries on from that t0 without announcing another."""
    cfg = config(extra="[[schedule]]\nat_s = 30.0\nlevel = 1\ntransform = { beta = 2.0 }")
    scene = Scene(cfg, LEADER)
    follower = Agent(cfg, FOLLOWER, scene.network.session(), MemoryBridge(), scene.clock, scene.clock)
    follower.declare()
    t0 = scene.now - 20.0
    scene.fleet.put(scene.keys.mission, encode(Mission(t0=t0)))
    follower.step(scene.now)
    assert follower.mission_t0 == t0
    tokens = [scene.fleet.liveliness().declare_token(scene.keys.alive(Label(1, 0, 2)))]
    scene.agent.declare()
    scene.bridge.place(scene.now, 0.0, 0.0, 0.0)
    for _ in range(5):
        scene.period()
        follower.step(scene.now)  # it answers the leader's question in its period
    assert scene.agent.mission_t0 == t0
    assert [decode(Mission, p).t0 for p in scene.published(scene.keys.mission)] == [t0], "no second start"
    # The schedule still comes, from the fleet's t0.
    while scene.now < t0 + 30.0 - SCHEDULE_LEAD_S + PERIOD_S:
        scene.period()
    (command,) = [decode(FormationMsg, p) for p in scene.published(scene.keys.formation(1))]
    assert command.start == pytest.approx(t0 + 30.0)
    assert len(tokens) == 1
