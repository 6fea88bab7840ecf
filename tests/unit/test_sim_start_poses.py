"""The simulator's start poses, taken in one pass, equal the config's per-robot start_pose."""

from __future__ import annotations

import numpy as np

from fleet.cli import REPO_ROOT
from fleet.config import FleetConfig, load_config
from sim.world import start_poses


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


def test_start_poses_match_start_pose_robot_by_robot() -> None:
    for config in (load_config(REPO_ROOT / "configs" / "example1.toml"), _tree_config()):
        expected = np.array([config.start_pose(n) for n in range(len(config.robot_labels()))])
        np.testing.assert_allclose(start_poses(config, config.formation()), expected, rtol=0, atol=1e-12)
