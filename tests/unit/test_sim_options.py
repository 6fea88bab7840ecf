"""Every frame and reference option, the leader paths and the rest policy, in the ideal run."""

from __future__ import annotations

import time

import numpy as np
import pytest

from fleet.config import FleetConfig, parse_config
from fleet.core.angles import wrap_angle
from fleet.ops.simulate import simulate

BASE = """
[fleet]
name = "opts"
[leader]
path = "{path}"
speed_mps = 1.0
radius_m = 8.0
ramp_s = 2.0
waypoints = [[12.0, 0.0], [18.0, 8.0], [12.0, 14.0]]
[gains]
kx = 1.5
ky = 1.0
ktheta = 1.5
[rest]
policy = "{rest}"
[[levels]]
children = 2
offsets = [[-2.0, 2.0], [-2.0, -2.0]]
frame = "{frame}"
reference = "{reference}"
[[levels]]
children = 2
parents = [0, 1]
offsets = [[-1.5, 0.0], [-1.5, 0.0]]
transform = {{ phi = 0.2 }}
frame = "{frame}"
reference = "{reference}"
[[schedule]]
at_s = 6.0
level = 1
transform = {{ beta = 0.6, gamma = 0.2 }}
duration_s = 4.0
[[schedule]]
at_s = 8.0
level = 2
transform = {{ alpha = 1.4 }}
duration_s = 3.0
[sim]
start_error = [0.4, -0.3, 0.2]
[robot]
max_speed_mps = 3.0
max_omega_radps = 3.0
"""


def config(path: str = "circle", frame: str = "world", reference: str = "virtual", rest: str = "park") -> FleetConfig:
    return parse_config(BASE.format(path=path, frame=frame, reference=reference, rest=rest))


@pytest.mark.parametrize("frame", ["world", "leader"])
@pytest.mark.parametrize("reference", ["virtual", "actual"])
def test_every_frame_and_reference_is_tracked_through_changes(frame: str, reference: str) -> None:
    result = simulate(config("circle", frame, reference), 30.0, time.time())
    error = result.formation_error_m()
    steps_per_s = round(float(1 / (result.t_s[1] - result.t_s[0])))
    # Tracking the parent's measured position couples a follower's error to its parent's, so
    # the chain settles more slowly (measured: 0.14 m at 5 s against 0.01 m for "virtual").
    bound = 0.05 if reference == "virtual" else 0.2
    # Settled before the changes, tracked through them (6–12 s), settled again at the end.
    assert error[5 * steps_per_s].max() < bound, error[5 * steps_per_s]
    assert error[6 * steps_per_s : 12 * steps_per_s].max() < bound
    assert error[-1].max() < 1e-3


def test_leader_frame_turns_the_formation_with_the_leader() -> None:
    world, leader = (simulate(config("circle", f), 20.0, 0.0) for f in ("world", "leader"))
    # Half-way round a circle of radius 8 at 1 m/s (after the 2 s ramp: 1 m), the leader has
    # turned by about 2.4 rad. In the world frame the slots keep their compass offsets; in the
    # leader's frame they turn with it.
    offset_world = world.slots[-1, 1] - world.slots[-1, 0]
    offset_leader = leader.slots[-1, 1] - leader.slots[-1, 0]
    heading = world.poses[-1, 0, 2]
    c, s = np.cos(heading), np.sin(heading)
    np.testing.assert_allclose(offset_leader, [[c, -s], [s, c]] @ offset_world, atol=1e-9)


@pytest.mark.parametrize("path", ["figure8", "waypoints"])
def test_new_paths_are_tracked(path: str) -> None:
    result = simulate(config(path), 25.0, 0.0)
    assert result.formation_error_m()[-1].max() < 0.02


def test_when_the_reference_stops_robots_park_on_their_slots() -> None:
    cfg = config("waypoints")
    result = simulate(cfg, 90.0, 0.0)  # the path ends after about 35 s, then the reference rests
    final = result.poses[-1]
    np.testing.assert_allclose(final[:, :2], result.slots[-1], atol=0.03)
    _, poses = cfg.formation().virtual_leaders(cfg.leader.build().at(1e6), 1e6)
    # Robots whose slot is reached also take the slot's heading (the path's last tangent).
    heading_error = np.abs(wrap_angle(final[:, 2] - poses.theta_rad))
    assert heading_error.max() < 0.05


def test_when_the_reference_stops_hold_keeps_robots_where_they_are() -> None:
    cfg = config("waypoints", rest="hold")
    result = simulate(cfg, 60.0, 0.0)
    stopped = result.t_s - result.t_s[0] > 45.0
    travel = np.linalg.norm(result.poses[stopped][-1, :, :2] - result.poses[stopped][0, :, :2], axis=-1)
    assert travel.max() == 0.0
