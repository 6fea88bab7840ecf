"""For every input, the safety filter's fast paths decide exactly as its plain ones."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from test_safety_properties import LIMITS, command, obstacle, pose

from fleet.core.safety import NeighbourList, filter_command, filter_fleet

move = st.tuples(st.floats(-0.17, 0.17), st.floats(-0.17, 0.17))  # |Δ − mean Δ| < 0.48 m


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(pose, command, move), min_size=2, max_size=14), st.lists(obstacle, max_size=2))
def test_fleet_with_a_list_built_elsewhere_decides_as_a_fresh_search(robots: list, obstacles: list) -> None:
    """The list was built where the robots stood before their last move (under skin/2 from the mean move)."""
    poses = np.array([p for p, _, _ in robots], dtype=float)
    nominal = np.array([c for _, c, _ in robots], dtype=float)
    before = poses[:, :2] - np.array([m for _, _, m in robots], dtype=float)
    verlet = NeighbourList(2.5, 1.0)
    verlet.pairs(before)
    xyr = np.array(obstacles, dtype=float).reshape(-1, 3)
    kept = filter_fleet(poses, nominal, LIMITS, 2.5, xyr, neighbours=verlet)
    fresh = filter_fleet(poses, nominal, LIMITS, 2.5, xyr)
    assert verlet.builds == 1
    for name in ("v_mps", "omega_radps", "active", "fallback", "deadlock", "closest_m"):
        np.testing.assert_array_equal(getattr(kept, name), getattr(fresh, name), err_msg=name)


@settings(max_examples=300, deadline=None)
@given(pose, command, st.lists(pose, max_size=8), st.lists(obstacle, max_size=3))
def test_one_robot_in_floats_decides_as_in_numpy(
    me: tuple[float, float, float], nominal: tuple[float, float], poses: list, obstacles: list
) -> None:
    """Zero measured velocities take the numpy path with the same rows (ū = 0)."""
    v, omega = nominal
    neighbours = np.array(poses, dtype=float).reshape(-1, 3)
    xyr = np.array(obstacles, dtype=float).reshape(-1, 3)
    fast = filter_command(*me, v, omega, neighbours, xyr, LIMITS)
    slow = filter_command(*me, v, omega, neighbours, xyr, LIMITS, np.zeros((len(poses), 2)), (0.0, 0.0))
    assert (fast.v_mps, fast.omega_radps, fast.active, fast.fallback) == (
        slow.v_mps,
        slow.omega_radps,
        slow.active,
        slow.fallback,
    )
    assert math.isclose(fast.closest_m, slow.closest_m, rel_tol=1e-12) or fast.closest_m == slow.closest_m
