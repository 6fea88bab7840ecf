"""The safety filter's fast paths decide as the slow ones: the Verlet list misses no pair, the fleet
form with a kept list equals the fleet form searching afresh, and the one-robot float path equals numpy."""

import math

import numpy as np
import pytest

from fleet.core.safety import NeighbourList, SafetyLimits, filter_command, filter_fleet, neighbour_pairs
from fleet.core.safety import _unordered_pairs as unordered_pairs

LIMITS = SafetyLimits(min_separation_m=0.5, max_speed_mps=1.0, max_omega_radps=2.0)


def random_walk(seed: int, robots: int, steps: int, side_m: float) -> list[np.ndarray]:
    """Poses (robots, 3) of robots wandering in a box, 2 cm to 12 cm a step, some of them close."""
    rng = np.random.default_rng(seed)
    poses = np.column_stack((rng.uniform(0, side_m, (robots, 2)), rng.uniform(-math.pi, math.pi, robots)))
    walk = []
    for _ in range(steps):
        poses = poses.copy()
        poses[:, 2] += rng.normal(0.0, 0.3, robots)
        speed = rng.uniform(0.02, 0.12, robots)
        poses[:, 0] += speed * np.cos(poses[:, 2])
        poses[:, 1] += speed * np.sin(poses[:, 2])
        walk.append(poses)
    return walk


def test_half_stencil_search_finds_the_pairs_of_the_full_one() -> None:
    rng = np.random.default_rng(5)
    for radius in (0.7, 1.3, 4.0):
        xy = rng.uniform(-10, 10, (400, 2))
        xy[1] = xy[0]  # coincident points are a pair too
        i, k = neighbour_pairs(xy, radius)
        up = i < k
        got_i, got_k, gap2 = unordered_pairs(xy, radius)
        np.testing.assert_allclose(gap2, np.sum((xy[got_i] - xy[got_k]) ** 2, axis=1))
        np.testing.assert_array_equal(got_i, i[up])
        np.testing.assert_array_equal(got_k, k[up])
    assert len(unordered_pairs(xy[:1], 1.0)[0]) == 0


def test_verlet_list_misses_no_pair_within_its_radius_and_rebuilds_only_when_robots_moved() -> None:
    walk = random_walk(1, 150, 120, 15.0)
    verlet = NeighbourList(2.0, 0.6)
    for poses in walk:
        i, k = verlet.pairs(poses[:, :2])
        want_i, want_k = neighbour_pairs(poses[:, :2], 2.0)
        kept = set(zip(i.tolist(), k.tolist(), strict=True))
        assert {(a, b) for a, b in zip(want_i.tolist(), want_k.tolist(), strict=True) if a < b} <= kept
        assert np.all(i < k) and np.all(np.diff(i) >= 0)
        # the nearest-neighbour candidates hold every robot's nearest within the radius
        near_i, near_k = verlet.nearest_pairs()
        gap = np.hypot(*(poses[near_i, :2] - poses[near_k, :2]).T)
        nearest = np.full(len(poses), np.inf)
        np.minimum.at(nearest, near_i, gap)
        np.minimum.at(nearest, near_k, gap)
        every = np.hypot(*(poses[:, None, :2] - poses[None, :, :2]).transpose(2, 0, 1))
        np.fill_diagonal(every, np.inf)
        truth = every.min(axis=1)
        sensed = truth <= 2.0
        np.testing.assert_array_equal(nearest[sensed], truth[sensed])
    # at most 12 cm a step, a rebuild at 30 cm moved: at least every third step, at most every step
    assert 120 / 3 >= verlet.builds >= 120 / 120
    assert verlet.builds < 60
    verlet.pairs(walk[0][:10, :2])  # a fleet of another size is searched afresh
    assert verlet.builds >= 2


def test_verlet_list_refuses_nonsense_and_a_radius_below_the_sensing_one() -> None:
    with pytest.raises(ValueError, match="skin_m"):
        NeighbourList(3.0, 0.0)
    poses = random_walk(2, 5, 1, 3.0)[0]
    with pytest.raises(ValueError, match="below the sensing radius"):
        filter_fleet(poses, np.zeros((5, 2)), LIMITS, 3.0, neighbours=NeighbourList(2.0, 0.5))


@pytest.mark.parametrize("with_velocities", [False, True])
def test_fleet_form_with_a_kept_list_equals_the_fresh_search_step_by_step(with_velocities: bool) -> None:
    rng = np.random.default_rng(3)
    walk = random_walk(4, 60, 80, 9.0)  # dense: many pairs bind, some robots fall back or deadlock
    obstacles = np.array([[4.0, 4.0, 0.5], [7.0, 2.0, 0.3]])
    verlet = NeighbourList(2.5, 0.5)
    active_seen = 0
    for poses in walk:
        nominal = np.column_stack((rng.uniform(-1.3, 1.3, 60), rng.uniform(-2.5, 2.5, 60)))
        velocities = rng.uniform(-0.5, 0.5, (60, 2)) if with_velocities else None
        fresh = filter_fleet(poses, nominal, LIMITS, 2.5, obstacles, velocities)
        kept = filter_fleet(poses, nominal, LIMITS, 2.5, obstacles, velocities, neighbours=verlet)
        for name in ("v_mps", "omega_radps", "active", "fallback", "deadlock", "closest_m"):
            np.testing.assert_array_equal(getattr(kept, name), getattr(fresh, name), err_msg=name)
        passed = ~fresh.active
        np.testing.assert_array_equal(fresh.v_mps[passed], nominal[passed, 0])
        np.testing.assert_array_equal(fresh.omega_radps[passed], nominal[passed, 1])
        active_seen += int(np.count_nonzero(fresh.active))
    assert active_seen > 100  # the walk did exercise the QP, not only pass-through


def test_fleet_closest_is_the_nearest_centre_within_the_sensing_radius() -> None:
    poses = random_walk(6, 80, 1, 12.0)[0]
    out = filter_fleet(poses, np.zeros((80, 2)), LIMITS, 1.5)
    gaps = np.hypot(*(poses[:, None, :2] - poses[None, :, :2]).transpose(2, 0, 1))
    np.fill_diagonal(gaps, np.inf)
    want = np.where(gaps.min(axis=1) <= 1.5, gaps.min(axis=1), np.inf)
    np.testing.assert_allclose(out.closest_m, want, rtol=1e-12)


def test_one_robot_float_path_decides_as_the_numpy_path() -> None:
    """Zero measured velocities send filter_command down the numpy path with the same rows (ū = 0)."""
    rng = np.random.default_rng(8)
    binding = 0
    for _ in range(400):
        count = int(rng.integers(0, 25))
        x, y, theta = (float(c) for c in rng.uniform(-1, 1, 3))
        poses = np.column_stack((rng.uniform(-3, 3, (count, 2)), rng.uniform(-3, 3, count)))
        obstacles = np.column_stack((rng.uniform(-3, 3, (2, 2)), rng.uniform(0.1, 0.5, 2)))[: int(rng.integers(0, 3))]
        v, omega = float(rng.uniform(-1.5, 1.5)), float(rng.uniform(-3, 3))
        fast = filter_command(x, y, theta, v, omega, poses, obstacles, LIMITS)
        slow = filter_command(x, y, theta, v, omega, poses, obstacles, LIMITS, np.zeros((count, 2)), (0.0, 0.0))
        assert (fast.active, fast.fallback, fast.deadlock) == (slow.active, slow.fallback, slow.deadlock)
        assert (fast.v_mps, fast.omega_radps) == (slow.v_mps, slow.omega_radps)
        assert fast.closest_m == pytest.approx(slow.closest_m, rel=1e-12)
        if not fast.active:
            assert fast.v_mps is v and fast.omega_radps is omega
        binding += fast.active
    assert 40 < binding < 360  # both paths were exercised


def test_verlet_list_of_a_fleet_driving_together_is_kept_and_stays_exact() -> None:
    """A common translation changes no distance: the list is kept however far the fleet drives."""
    rng = np.random.default_rng(9)
    start = np.column_stack((rng.uniform(0, 12, 120), rng.uniform(0, 12, 120)))
    verlet = NeighbourList(2.0, 0.5)
    for step in range(60):
        xy = start + np.array([0.7, -0.4]) * step + rng.uniform(-0.02, 0.02, start.shape)  # 41 m, ±2 cm
        i, k = verlet.pairs(xy)
        want_i, want_k = neighbour_pairs(xy, 2.0)
        kept = set(zip(i.tolist(), k.tolist(), strict=True))
        assert {(a, b) for a, b in zip(want_i.tolist(), want_k.tolist(), strict=True) if a < b} <= kept
    assert verlet.builds == 1
    last = xy.copy()
    last[0] += 0.3  # one robot 30 cm on its own: more than skin/2
    verlet.pairs(last)
    assert verlet.builds == 2
