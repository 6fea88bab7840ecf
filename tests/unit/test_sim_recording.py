"""A sim recording carries what agents publish: every reference holds the fleet leader's heading
and its rates, so a "leader"-frame level's slot follows from its parent's recorded reference."""

from __future__ import annotations

import math

import pytest

from fleet.config import parse_config
from fleet.contract.keys import Keys
from fleet.contract.wire import SCHEDULE_LEAD_S, FormationMsg, Message, Mission, Reference
from fleet.ops.simulate import simulate
from fleet.runtime.references import heading_of, kinematics_of

CONFIG = """
[fleet]
name = "heading"
rate_hz = 20.0
[leader]
path = "circle"
radius_m = 6.0
speed_mps = 1.0
ramp_s = 1.0
[[levels]]
children = 2
offsets = [[-2.0, 1.5], [-2.0, -1.5]]
frame = "leader"
transform = { phi = 0.3, beta = 0.8 }
[[levels]]
children = 2
offsets = [[-1.5, 0.0], [-1.5, 0.5]]
frame = "leader"
"""


class ListRecorder:
    def __init__(self) -> None:
        self.messages: list[tuple[str, Message, float]] = []

    def write(self, key: str, message: Message, log_time_s: float) -> None:
        self.messages.append((key, message, log_time_s))


def test_recorded_references_carry_the_leaders_heading_as_agents_publish_it() -> None:
    config = parse_config(CONFIG)
    recorder = ListRecorder()
    t0_s = 1.7e9
    simulate(config, 4.0, t0_s, recorder)
    keys = Keys(config.fleet.name)
    path = config.leader.build()
    formation = config.formation()
    robots = config.hierarchy.robots
    by_time: dict[float, dict[str, Reference]] = {}
    for key, message, t_s in recorder.messages:
        if isinstance(message, Reference):
            by_time.setdefault(t_s, {})[key] = message
    assert len(by_time) == 81
    turning = 0
    for t_s, references in by_time.items():
        leader = path.at(round((t_s - t0_s) / config.period_s) * config.period_s)  # the sim's own clock
        for robot in robots:
            reference = references[keys.reference(robot.label)]
            assert (reference.leader_theta, reference.leader_omega, reference.leader_domega) == pytest.approx(
                (leader.theta_rad, leader.omega_radps, leader.domega_radps2), abs=1e-12
            )
            if robot.reference is None:
                continue
            # what this robot's agent publishes, given its reference robot's message
            parent = references[keys.reference(robots[robot.reference].label)]
            point, pose = formation.slot(
                robot.number, kinematics_of(parent), parent.theta, t_s, heading_of(parent, 0.0)
            )
            assert (reference.x, reference.y, reference.vx, reference.vy) == pytest.approx(
                (*point.position_m, *point.velocity_mps), abs=1e-9
            )
            assert reference.theta == pytest.approx(float(pose.theta_rad), abs=1e-9)
        turning += abs(leader.omega_radps) > 0.1 and abs(math.sin(leader.theta_rad)) > 0.1
    assert turning > 20  # the leader turned and its heading was far from 0 for much of the run


def test_the_mission_and_the_schedule_are_recorded_as_the_leader_announces_them() -> None:
    config = parse_config(
        CONFIG + "\n[[schedule]]\nat_s = 3.0\nlevel = 2\ntransform = { alpha = 1.4 }\nduration_s = 2.0\n"
    )
    recorder = ListRecorder()
    t0_s = 1.7e9
    simulate(config, 1.0, t0_s, recorder)
    keys = Keys(config.fleet.name)
    (mission_key, mission, mission_t), (formation_key, command, formation_t) = recorder.messages[:2]
    assert (mission_key, mission, mission_t) == (keys.mission, Mission(t0=t0_s), t0_s)
    assert formation_key == keys.formation(2) and formation_t == t0_s + 3.0 - SCHEDULE_LEAD_S
    assert command == FormationMsg(phi=0.0, alpha=1.4, beta=1.0, gamma=0.0, start=t0_s + 3.0, duration=2.0)
