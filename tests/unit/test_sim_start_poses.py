"""Where simulated robots start: every slot before the fleet moves, taken in one pass, plus the
followers' `[sim] start_error`; one implementation serves the simulator and every bridge."""

from __future__ import annotations

import numpy as np
import pytest

from fleet.cli import REPO_ROOT
from fleet.config import FleetConfig, load_config
from fleet.core.formation import Heading


def _tree_config() -> FleetConfig:
    return FleetConfig.model_validate(
        {
            "fleet": {"name": "tree"},
            "leader": {"path": "line", "speed_mps": 0.5, "start": [1.0, -2.0, 0.4]},
            "levels": [
                {"children": 2, "offsets": [[0.0, 2.0], [0.0, -2.0]], "frame": "leader"},
                {
                    "children": 3,
                    "offsets": [[-2.0, 0.0], [-2.0, 1.0], [-2.0, -1.0]],
                    "parents": [0, 1, 1],
                    "reference": "actual",
                },
            ],
            "sim": {"start_error": [0.3, -0.1, 0.05]},
        }
    )


@pytest.mark.parametrize("config", [load_config(REPO_ROOT / "configs" / "example1.toml"), _tree_config()])
def test_start_poses_are_the_slots_at_rest_robot_by_robot_plus_the_start_error(config: FleetConfig) -> None:
    formation = config.formation()
    leader = config.leader.build().at(0.0)
    heading = Heading(leader.theta_rad, leader.omega_radps, leader.domega_radps2)
    robots = config.hierarchy.robots
    points: list = [leader.kinematics()] + [None] * (len(robots) - 1)
    thetas = [leader.theta_rad] + [0.0] * (len(robots) - 1)
    for robot in robots[1:]:  # one step of T at a time, from each robot's reference, as an agent takes it
        assert robot.reference is not None and points[robot.reference] is not None
        points[robot.number], pose = formation.slot(
            robot.number, points[robot.reference], thetas[robot.reference], 0.0, heading
        )
        thetas[robot.number] = float(pose.theta_rad)
    expected = np.array([[*points[n].position_m, thetas[n]] for n in range(len(robots))])
    expected[1:] += np.asarray(config.sim.start_error)

    np.testing.assert_allclose(config.start_poses, expected, rtol=0, atol=1e-12)
    for n in range(len(robots)):
        assert config.start_pose(n) == tuple(float(v) for v in config.start_poses[n])
    assert not config.start_poses.flags.writeable  # taken once per config and shared: nobody may move it
