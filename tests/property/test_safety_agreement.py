"""The reciprocal halves tightened by δ: a pair whose two ū differ by at most 2δ keeps ḣ ≥ −γh (fleet.core.safety)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.core.safety import (
    SafetyLimits,
    barrier_rows,
    filter_command,
    filter_fleet,
    lookahead_points,
    to_point_velocity,
    velocity_agreement_mps,
)

LIMITS = SafetyLimits(min_separation_m=0.5, max_speed_mps=1.0, max_omega_radps=2.0, velocity_agreement_mps=0.08)
DELTA = LIMITS.agreement_mps

coordinate = st.floats(-2.0, 2.0, allow_nan=False)
heading = st.floats(-math.pi, math.pi, allow_nan=False)
pose = st.tuples(coordinate, coordinate, heading)
velocity = st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5))
unit = st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0))
command = st.tuples(st.floats(-1.0, 1.0), st.floats(-2.0, 2.0))


def barrier(p_i: np.ndarray, p_k: np.ndarray) -> float:
    return float(np.sum((p_i - p_k) ** 2) - LIMITS.robot_distance_m**2)


def within_two_delta(mean: np.ndarray, towards: tuple[float, float], fraction: float) -> np.ndarray:
    """A second ū at most 2δ from `mean`."""
    step = np.array(towards, dtype=float)
    norm = float(np.hypot(*step))
    return mean if norm == 0.0 else mean + step / norm * 2.0 * DELTA * fraction


def onto_row(a: np.ndarray, b: float, u: np.ndarray) -> np.ndarray:
    """u, moved onto its half-plane a·u ≤ b when it lies outside (a unit)."""
    excess = float(a @ u) - b
    return u - max(excess, 0.0) * a


@settings(max_examples=400, deadline=None)
@given(pose, pose, velocity, unit, st.floats(0.0, 1.0), velocity, velocity)
def test_any_commands_satisfying_both_halves_keep_the_pair(
    me: tuple, other: tuple, mean: tuple, towards: tuple, fraction: float, u_i: tuple, u_k: tuple
) -> None:
    """Robot i's row from its ū_i, robot k's from its ū_k, |ū_i − ū_k| ≤ 2δ: any u_i, u_k satisfying them."""
    p_i = lookahead_points(me[0], me[1], me[2], LIMITS.lookahead_m)
    p_k = lookahead_points(other[0], other[1], other[2], LIMITS.lookahead_m)
    if np.hypot(*(p_i - p_k)) < 1e-6:
        return  # coincident points: no row to take
    mean_i = np.array(mean, dtype=float)
    mean_k = within_two_delta(mean_i, towards, fraction)
    a_i, b_i = barrier_rows(p_i, p_k[None], np.zeros((0, 3)), LIMITS, mean_i[None])
    a_k, b_k = barrier_rows(p_k, p_i[None], np.zeros((0, 3)), LIMITS, mean_k[None])
    ui = onto_row(a_i[0], float(b_i[0]), np.array(u_i, dtype=float))
    uk = onto_row(a_k[0], float(b_k[0]), np.array(u_k, dtype=float))
    h_dot = 2.0 * float((p_i - p_k) @ (ui - uk))
    h = barrier(p_i, p_k)
    assert h_dot >= -LIMITS.gain_per_s * h - 1e-9 * (1.0 + abs(h))


@settings(max_examples=200, deadline=None)
@given(pose, pose, command, command, velocity, unit, st.floats(0.0, 1.0))
def test_two_filters_apart_keep_the_pair(
    me: tuple, other: tuple, nom_i: tuple, nom_k: tuple, mean: tuple, towards: tuple, fraction: float
) -> None:
    """Each robot's filter_command on its own ū (within 2δ of the other's): their commands keep ḣ ≥ −γh,
    unless one of them had no command satisfying its rows (fallback)."""
    mean_i = np.array(mean, dtype=float)
    mean_k = within_two_delta(mean_i, towards, fraction)
    mine = filter_command(*me, *nom_i, np.array([other]), None, LIMITS, mean_point_velocities=mean_i[None])
    theirs = filter_command(*other, *nom_k, np.array([me]), None, LIMITS, mean_point_velocities=mean_k[None])
    if mine.fallback or theirs.fallback:
        return
    look = LIMITS.lookahead_m
    p_i, p_k = lookahead_points(me[0], me[1], me[2], look), lookahead_points(other[0], other[1], other[2], look)
    ui = to_point_velocity(me[2], mine.v_mps, mine.omega_radps, look)
    uk = to_point_velocity(other[2], theirs.v_mps, theirs.omega_radps, look)
    h = barrier(p_i, p_k)
    assert 2.0 * float((p_i - p_k) @ (ui - uk)) >= -LIMITS.gain_per_s * h - 1e-7 * (1.0 + abs(h))


@settings(max_examples=300, deadline=None)
@given(pose, command, st.lists(st.tuples(pose, st.one_of(velocity, st.none())), max_size=8))
def test_one_robot_in_floats_decides_as_in_numpy_with_means(me: tuple, nominal: tuple, neighbours: list) -> None:
    """With ū (NaN rows: plain halves) the float pass-through test decides as the numpy rows do."""
    poses = np.array([p for p, _ in neighbours], dtype=float).reshape(-1, 3)
    means = np.array([(math.nan, math.nan) if m is None else m for _, m in neighbours], dtype=float).reshape(-1, 2)
    fast = filter_command(*me, *nominal, poses, None, LIMITS, mean_point_velocities=means)
    look = LIMITS.lookahead_m
    point = lookahead_points(me[0], me[1], me[2], look)
    a, b = barrier_rows(
        point, lookahead_points(poses[:, 0], poses[:, 1], poses[:, 2], look), np.zeros((0, 3)), LIMITS, means
    )
    v = min(max(nominal[0], -LIMITS.max_speed_mps), LIMITS.max_speed_mps)
    omega = min(max(nominal[1], -LIMITS.max_omega_radps), LIMITS.max_omega_radps)
    binds = bool(np.any(a @ to_point_velocity(me[2], v, omega, look) > b))
    assert fast.active == binds or fast.fallback
    if not binds:
        assert (fast.v_mps, fast.omega_radps) == nominal  # the nominal's own floats


def test_the_default_delta_is_a_period_of_the_assumed_point_acceleration() -> None:
    """s·W·T: 1.02 m/s × 2 rad/s × 0.02 s for V = 1 m/s, W = 2 rad/s, l = 0.1 m at 50 Hz."""
    assert velocity_agreement_mps(LIMITS, 0.02) == math.hypot(1.0, 0.2) * 2.0 * 0.02


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(pose, command, command), min_size=2, max_size=10))
def test_the_fleet_screen_with_velocities_misses_no_robot_a_row_binds(robots: list) -> None:
    """filter_fleet with measured velocities (its screen bounds |u_i − ū| + δ) decides as each robot's own
    filter_command with the same velocities and its neighbours within the sensing radius."""
    radius_m = 2.5
    poses = np.array([p for p, _, _ in robots], dtype=float)
    nominal = np.array([c for _, c, _ in robots], dtype=float)
    measured = np.array([m for _, _, m in robots], dtype=float)
    fleet = filter_fleet(poses, nominal, LIMITS, radius_m, None, measured)
    for i in range(len(robots)):
        near = [k for k in range(len(robots)) if k != i and np.hypot(*(poses[k, :2] - poses[i, :2])) <= radius_m]
        own = filter_command(
            *poses[i], *nominal[i], poses[near], None, LIMITS, measured[near], (measured[i, 0], measured[i, 1])
        )
        assert bool(fleet.active[i]) == own.active
        assert fleet.v_mps[i] == pytest.approx(own.v_mps, abs=1e-9)
        assert fleet.omega_radps[i] == pytest.approx(own.omega_radps, abs=1e-8)


def test_the_fleet_screen_counts_the_neighbours_measured_motion() -> None:
    """Robot 0 stands; robot 1, 1 m ahead facing it, drives at it at 1 m/s and means to slow to 0.5 m/s: ū is
    0.5 m/s towards robot 0, whose reciprocal half then asks it to back away, though neither's own command
    relative to its own motion would bind anything."""
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, math.pi]])
    nominal = np.array([[0.0, 0.0], [0.5, 0.0]])
    measured = np.array([[0.0, 0.0], [1.0, 0.0]])
    fleet = filter_fleet(poses, nominal, LIMITS, 2.5, None, measured)
    own = filter_command(*poses[0], 0.0, 0.0, poses[1:], None, LIMITS, measured[1:], (0.0, 0.0))
    assert own.active and own.v_mps < 0.0
    assert fleet.active[0] and fleet.v_mps[0] == pytest.approx(own.v_mps, abs=1e-12)
