"""The collision-safety filter: head-on, crossing, overtaking, boxed in, pass-through, and closed loops at 50 Hz."""

import math

import numpy as np
import pytest

from fleet.core.angles import wrap_angle
from fleet.core.safety import (
    FEASIBILITY_TOL,
    SafeCommand,
    SafetyLimits,
    barrier_rows,
    filter_command,
    filter_fleet,
    from_point_velocity,
    least_violation,
    limit_rows,
    lookahead_points,
    minimum_sensing_radius_m,
    neighbour_pairs,
    smooth_sensing_radius_m,
    to_point_velocity,
)
from fleet.core.unicycle import VehicleLimits, VehicleState, step

LIMITS = SafetyLimits(min_separation_m=0.5, max_speed_mps=1.0, max_omega_radps=2.0)
RATE_HZ = 50.0


def rows_of(x: float, y: float, theta: float, poses: np.ndarray, obstacles: np.ndarray) -> tuple[np.ndarray, ...]:
    look = LIMITS.lookahead_m
    point = lookahead_points(np.array(x), np.array(y), np.array(theta), look)
    points = lookahead_points(poses[:, 0], poses[:, 1], poses[:, 2], look)
    return barrier_rows(point, points.reshape(-1, 2), obstacles.reshape(-1, 3), LIMITS)


def assert_safe(x: float, y: float, theta: float, poses: np.ndarray, obstacles: np.ndarray, cmd: SafeCommand) -> None:
    """The command obeys the limits and, unless it is the fallback, every barrier row."""
    assert abs(cmd.v_mps) <= LIMITS.max_speed_mps
    assert abs(cmd.omega_radps) <= LIMITS.max_omega_radps
    a, b = rows_of(x, y, theta, poses, obstacles)
    u = to_point_velocity(theta, cmd.v_mps, cmd.omega_radps, LIMITS.lookahead_m)
    if not cmd.fallback:
        assert np.all(a @ u <= b + 1e-8)


def test_limits_refuse_nonsense() -> None:
    with pytest.raises(ValueError, match="lookahead_m"):
        SafetyLimits(0.5, 1.0, 2.0, lookahead_m=0.0)
    with pytest.raises(ValueError, match="gain_per_s"):
        SafetyLimits(0.5, 1.0, 2.0, gain_per_s=-1.0)
    with pytest.raises(ValueError, match="min_separation_m"):
        SafetyLimits(-0.1, 1.0, 2.0)
    with pytest.raises(ValueError, match="deadlock_fraction"):
        SafetyLimits(0.5, 1.0, 2.0, deadlock_fraction=1.0)


def test_point_velocity_map_is_invertible_and_the_limits_are_its_rectangle() -> None:
    theta = np.array([0.3, -2.0, 3.0])
    v, omega = np.array([0.4, -1.0, 0.0]), np.array([2.0, -0.5, 1.0])
    u = to_point_velocity(theta, v, omega, 0.1)
    back_v, back_omega = from_point_velocity(theta, u, 0.1)
    np.testing.assert_allclose(back_v, v, atol=1e-12)
    np.testing.assert_allclose(back_omega, omega, atol=1e-12)
    a, b = limit_rows(theta, LIMITS)
    corner = to_point_velocity(theta, np.full(3, 1.0), np.full(3, 2.0), 0.1)
    np.testing.assert_allclose(np.max(np.einsum("nmk,nk->nm", a, corner) - b, axis=1), 0.0, atol=1e-12)


def test_no_neighbour_passes_the_command_through_bit_for_bit() -> None:
    v, omega = 0.123456789, -0.987654321
    cmd = filter_command(0.0, 0.0, 0.0, v, omega, None, None, LIMITS)
    assert cmd.v_mps is v and cmd.omega_radps is omega
    assert not cmd.active and not cmd.fallback and cmd.closest_m == math.inf


def test_far_neighbour_passes_even_an_over_limit_command_through_unchanged() -> None:
    v, omega = 3.0, 5.0  # the vehicle saturates these exactly as it would without the filter
    cmd = filter_command(0.0, 0.0, 0.0, v, omega, np.array([[5.0, 0.0, math.pi]]), None, LIMITS)
    assert cmd.v_mps is v and cmd.omega_radps is omega and not cmd.active
    assert cmd.closest_m == pytest.approx(5.0)


def test_head_on_slows_the_approach_and_is_mirror_symmetric() -> None:
    me, other = (0.0, 0.0, 0.0), (1.0, 0.0, math.pi)
    cmd_me = filter_command(*me, 1.0, 0.0, np.array([other]), None, LIMITS)
    cmd_other = filter_command(*other, 1.0, 0.0, np.array([me]), None, LIMITS)
    assert cmd_me.active and not cmd_me.fallback
    # lookahead points 0.8 apart, D = 0.7: each may close at γ(0.8² − 0.7²)/(4·0.8) = 0.1875 m/s
    assert cmd_me.v_mps == pytest.approx(0.1875, abs=1e-9)
    assert cmd_me.v_mps == pytest.approx(cmd_other.v_mps, abs=1e-12)
    assert cmd_me.omega_radps == pytest.approx(cmd_other.omega_radps, abs=1e-12)
    assert_safe(*me, np.array([other]), np.zeros((0, 3)), cmd_me)


def test_head_on_at_the_barrier_breaks_the_deadlock_to_the_right() -> None:
    me, other = (0.0, 0.0, 0.0), (0.9, 0.0, math.pi)  # lookahead points exactly D apart
    cmd = filter_command(*me, 1.0, 0.0, np.array([other]), None, LIMITS)
    assert cmd.deadlock and cmd.active and not cmd.fallback
    assert cmd.omega_radps < -0.5  # turns right (clockwise), without closing in
    assert abs(cmd.v_mps) < 1e-9
    assert_safe(*me, np.array([other]), np.zeros((0, 3)), cmd)


def test_crossing_changes_the_command_and_keeps_the_barrier() -> None:
    me, other = (-0.6, 0.0, 0.0), (0.0, -0.6, math.pi / 2)
    cmd = filter_command(*me, 1.0, 0.0, np.array([other]), None, LIMITS)
    assert cmd.active and not cmd.fallback
    assert cmd.v_mps < 1.0
    assert_safe(*me, np.array([other]), np.zeros((0, 3)), cmd)


def test_overtaking_brakes_the_faster_robot_behind() -> None:
    me, ahead = (0.0, 0.0, 0.0), (0.8, 0.0, 0.0)
    cmd = filter_command(*me, 1.0, 0.0, np.array([ahead]), None, LIMITS)
    assert cmd.active and cmd.v_mps < 0.5
    assert_safe(*me, np.array([ahead]), np.zeros((0, 3)), cmd)
    # the one ahead, driving away, is left alone
    lead = filter_command(*ahead, 0.3, 0.0, np.array([me]), None, LIMITS)
    assert not lead.active and lead.v_mps == 0.3


def test_reciprocal_form_lets_the_follower_close_on_a_leader_driving_away() -> None:
    me, ahead = (0.0, 0.0, 0.0), (0.8, 0.0, 0.0)
    plain = filter_command(*me, 1.0, 0.0, np.array([ahead]), None, LIMITS)
    moving = filter_command(
        *me,
        1.0,
        0.0,
        np.array([ahead]),
        None,
        LIMITS,
        neighbour_velocities=np.array([[0.5, 0.0]]),
        own_velocity=(0.5, 0),
    )
    assert moving.v_mps > plain.v_mps
    with pytest.raises(ValueError, match="both or neither"):
        filter_command(*me, 1.0, 0.0, np.array([ahead]), None, LIMITS, neighbour_velocities=np.array([[0.5, 0.0]]))


def test_obstacle_ahead_is_kept_at_its_radius_plus_half_the_separation() -> None:
    obstacle = np.array([[1.0, 0.0, 0.3]])
    cmd = filter_command(0.0, 0.0, 0.0, 1.0, 0.0, None, obstacle, LIMITS)
    # D = 0.3 + 0.25 + 0.1 = 0.65 from a point 0.9 away: closes at γ(0.81 − 0.4225)/(2·0.9)
    assert cmd.v_mps == pytest.approx(4.0 * (0.81 - 0.4225) / 1.8, abs=1e-9)
    assert cmd.closest_m == pytest.approx(0.7)


def test_boxed_in_by_obstacles_with_room_keeps_every_barrier() -> None:
    ring = np.array([[1.0, 0.0, 0.3], [-1.0, 0.0, 0.3], [0.0, 1.0, 0.3], [0.0, -1.0, 0.3]])
    for theta in np.linspace(-3.0, 3.0, 7):
        cmd = filter_command(0.0, 0.0, float(theta), 1.0, 1.5, None, ring, LIMITS)
        assert not cmd.fallback
        assert_safe(0.0, 0.0, float(theta), np.zeros((0, 3)), ring, cmd)


def test_boxed_in_beyond_its_barriers_falls_back_to_the_least_violating_command() -> None:
    tight = np.array([[0.6, 0.0, 0.3], [-0.6, 0.0, 0.3], [0.0, 0.6, 0.3], [0.0, -0.6, 0.3]])
    cmd = filter_command(0.0, 0.0, 0.0, 1.0, 0.0, None, tight, LIMITS)
    assert cmd.fallback and cmd.active
    assert abs(cmd.v_mps) <= LIMITS.max_speed_mps and abs(cmd.omega_radps) <= LIMITS.max_omega_radps
    a, b = rows_of(0.0, 0.0, 0.0, np.zeros((0, 3)), tight)
    la, lb = limit_rows(np.array(0.0), LIMITS)
    _, t_star = least_violation(a, b, la, lb)
    u = to_point_velocity(0.0, cmd.v_mps, cmd.omega_radps, LIMITS.lookahead_m)
    assert np.max(a @ u - b) <= t_star + 1e-8
    # no command within the limits does better: a grid over the rectangle
    vs, ws = np.meshgrid(np.linspace(-1, 1, 81), np.linspace(-2, 2, 81))
    grid = to_point_velocity(0.0, vs.ravel(), ws.ravel(), LIMITS.lookahead_m)
    assert np.min(np.max(grid @ a.T - b, axis=1)) >= t_star - 1e-9
    # and stopping is no better than the fallback
    assert np.max(-b) >= t_star


def test_pushed_by_a_neighbour_towards_a_wall_the_fallback_keeps_the_wall() -> None:
    """A neighbour 0.2 m behind (deep inside the pair's barrier: its row asks for 2.25 m/s forward, beyond the
    limits) and an obstacle ahead whose row allows 0.19 m/s: no command keeps both. The neighbour runs the
    same filter and makes way too; the obstacle does not. So the fallback keeps the obstacle's row whole and
    relaxes the pair's, where splitting the violation evenly (the old fallback) drove at full speed into the
    wall's barrier."""
    behind = np.array([[-0.2, 0.0, 0.0]])
    wall = np.array([[0.6, 0.0, 0.1]])
    a, b = rows_of(0.0, 0.0, 0.0, behind, wall)
    assert b[0] == pytest.approx(-2.25) and b[1] == pytest.approx(0.19), "the rows the docstring works out"
    la, lb = limit_rows(np.array(0.0), LIMITS)
    u_even, t_even = least_violation(a, b, la, lb)
    assert t_even > 0.0 and a[1] @ u_even - b[1] > 0.8, "the even split breaks the wall's row"
    one = filter_command(0.0, 0.0, 0.0, 1.0, 0.0, behind, wall, LIMITS)
    assert one.fallback
    both = filter_fleet(np.vstack(([0.0, 0.0, 0.0], behind)), np.array([[1.0, 0.0], [0.0, 0.0]]), LIMITS, 3.0, wall)
    assert both.fallback[0]
    for v_mps, omega_radps in ((one.v_mps, one.omega_radps), (both.v_mps[0], both.omega_radps[0])):
        u = to_point_velocity(0.0, v_mps, omega_radps, LIMITS.lookahead_m)
        assert a[1] @ u <= b[1] + 1e-8, f"the wall's row kept ({a[1] @ u:.3f} <= {b[1]:.3f})"
        assert u[0] == pytest.approx(b[1], abs=1e-6), "and as far from the neighbour as the wall allows"


def test_fleet_form_equals_the_single_robot_form() -> None:
    rng = np.random.default_rng(7)
    states = np.column_stack((rng.uniform(-2, 2, 12), rng.uniform(-2, 2, 12), rng.uniform(-3, 3, 12)))
    nominal = np.column_stack((rng.uniform(-1.2, 1.2, 12), rng.uniform(-2.5, 2.5, 12)))
    obstacles = np.array([[0.0, 0.0, 0.4], [1.5, -1.0, 0.2]])
    radius = 2.0
    out = filter_fleet(states, nominal, LIMITS, radius, obstacles)
    assert np.any(out.active) and not np.all(out.active)
    for i in range(12):
        near = [k for k in range(12) if k != i and math.dist(states[i, :2], states[k, :2]) <= radius]
        edge = np.hypot(*(obstacles[:, :2] - states[i, :2]).T) - obstacles[:, 2]
        one = filter_command(*states[i], *nominal[i], states[near], obstacles[edge <= radius], LIMITS)
        assert (one.active, one.fallback, one.deadlock) == (out.active[i], out.fallback[i], out.deadlock[i])
        assert one.v_mps == pytest.approx(out.v_mps[i], abs=1e-7)
        assert one.omega_radps == pytest.approx(out.omega_radps[i], abs=1e-6)
        assert one.closest_m == pytest.approx(out.closest_m[i])
        if not one.active:
            assert out.v_mps[i] == nominal[i, 0] and out.omega_radps[i] == nominal[i, 1]


def test_neighbour_grid_finds_exactly_the_pairs_within_the_radius() -> None:
    rng = np.random.default_rng(3)
    xy = rng.uniform(-10, 10, (300, 2))
    i, k = neighbour_pairs(xy, 1.3)
    dist = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))
    want_i, want_k = np.nonzero((dist <= 1.3) & ~np.eye(300, dtype=bool))
    np.testing.assert_array_equal(i, want_i)
    np.testing.assert_array_equal(k, want_k)
    assert len(neighbour_pairs(xy[:1], 1.0)[0]) == 0


def test_sensing_radii() -> None:
    # D = 0.7, 2l = 0.2, point speed √(1 + 0.04): at 50 Hz
    assert minimum_sensing_radius_m(LIMITS, 0.02) == pytest.approx(0.9 + 0.04 * math.sqrt(1.04))
    s = math.sqrt(1.04)
    smooth = smooth_sensing_radius_m(LIMITS)
    rho = smooth - 0.2  # at that lookahead distance a neighbour's row allows the full point speed
    assert LIMITS.gain_per_s * (rho**2 - 0.49) / (4 * rho) == pytest.approx(s)


# Closed loops: robots driving to goals through each other at 50 Hz on the vehicle integrator.


def go_to(state: VehicleState, goals: np.ndarray) -> np.ndarray:
    """A plain nominal: full speed at the goal, turning toward it."""
    dx, dy = goals[:, 0] - state.x_m, goals[:, 1] - state.y_m
    heading_error = wrap_angle(np.arctan2(dy, dx) - state.theta_rad)
    return np.column_stack((np.minimum(1.0, np.hypot(dx, dy)) * np.cos(heading_error), 3.0 * heading_error))


def drive(
    starts: np.ndarray, goals: np.ndarray, seconds: float, velocities: bool, obstacles: np.ndarray | None = None
) -> dict:
    state = VehicleState.at(starts[:, 0], starts[:, 1], starts[:, 2])
    vehicle = VehicleLimits(LIMITS.max_speed_mps, LIMITS.max_omega_radps)
    closest, obstacle_gap, deadlocks, fallbacks = math.inf, math.inf, 0, 0
    for _ in range(int(seconds * RATE_HZ)):
        measured = np.column_stack((state.v_mps, state.omega_radps)) if velocities else None
        poses = np.column_stack((state.x_m, state.y_m, state.theta_rad))
        out = filter_fleet(poses, go_to(state, goals), LIMITS, 3.0, obstacles, measured)
        deadlocks += int(out.deadlock.sum())
        fallbacks += int(out.fallback.sum())
        step(state, out.v_mps, out.omega_radps, 1.0 / RATE_HZ, vehicle)
        xy = np.column_stack((state.x_m, state.y_m))
        dist = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1)) + np.diag(np.full(len(xy), np.inf))
        closest = min(closest, float(dist.min()))
        if obstacles is not None:
            gap = np.hypot(*(xy[:, None] - obstacles[None, :, :2]).transpose(2, 0, 1)) - obstacles[None, :, 2]
            obstacle_gap = min(obstacle_gap, float(gap.min()))
    error = np.hypot(goals[:, 0] - state.x_m, goals[:, 1] - state.y_m)
    return {"closest": closest, "error": error, "deadlocks": deadlocks, "fallbacks": fallbacks, "gap": obstacle_gap}


@pytest.mark.parametrize("velocities", [False, True])
def test_closed_loop_head_on_robots_pass_each_other(velocities: bool) -> None:
    run = drive(np.array([[-3.0, 0.0, 0.0], [3.0, 0.0, math.pi]]), np.array([[3.0, 0.0], [-3.0, 0.0]]), 20, velocities)
    assert run["closest"] >= LIMITS.min_separation_m
    assert run["deadlocks"] > 0  # exactly face to face: only the breaker gets them past
    assert np.all(run["error"] < 0.05)  # both reached the other's start
    assert run["fallbacks"] == 0


@pytest.mark.parametrize("velocities", [False, True])
def test_closed_loop_crossing_and_overtaking_keep_their_distance(velocities: bool) -> None:
    cross = drive(
        np.array([[-3.0, 0.0, 0.0], [0.0, -3.0, math.pi / 2]]), np.array([[3.0, 0.0], [0.0, 3.0]]), 25, velocities
    )
    assert cross["closest"] >= LIMITS.min_separation_m and np.all(cross["error"] < 0.1)
    four = np.array([[-3.0, 0.0, 0.0], [0.0, -3.0, math.pi / 2], [3.0, 0.0, math.pi], [0.0, 3.0, -math.pi / 2]])
    jam = drive(four, -four[:, :2], 30, velocities)
    assert jam["closest"] >= LIMITS.min_separation_m and np.all(jam["error"] < 0.05)
    overtake = drive(np.array([[-3.0, 0.0, 0.0], [-1.5, 0.0, 0.0]]), np.array([[6.0, 0.0], [3.0, 0.0]]), 20, velocities)
    assert overtake["closest"] >= LIMITS.min_separation_m and np.all(overtake["error"] < 0.05)


def test_closed_loop_circle_swap_of_eight_with_measured_velocities() -> None:
    angles = np.linspace(0, 2 * math.pi, 8, endpoint=False)
    starts = np.column_stack((3 * np.cos(angles), 3 * np.sin(angles), angles + math.pi))
    run = drive(starts, -starts[:, :2], 30, velocities=True)
    assert run["closest"] >= LIMITS.min_separation_m
    assert np.all(run["error"] < 0.05)


def test_closed_loop_obstacle_on_the_path_is_driven_round() -> None:
    obstacle = np.array([[0.0, 0.0, 0.5]])
    run = drive(np.array([[-3.0, 0.0, 0.0]]), np.array([[3.0, 0.0]]), 20, False, obstacle)
    assert run["gap"] >= LIMITS.min_separation_m / 2
    assert np.all(run["error"] < 0.05)
    assert FEASIBILITY_TOL < 1e-6


def late_approach(gain_per_s: float, dead_s: float, lag_s: float, margin_m: float = 0.0) -> float:
    """A robot sent at 2 m/s straight at an obstacle of 0.4 m, its filter at 20 Hz, its vehicle answering
    each command `dead_s` late and following it with a first-order lag of `lag_s`: its closest to the edge."""
    limits = SafetyLimits(0.5, 2.0, 2.0, gain_per_s=gain_per_s, margin_m=margin_m)
    vehicle = VehicleLimits(2.0, 2.0, 100.0, lag_s)
    state = VehicleState.at(np.array([-4.0]), np.array([0.05]), np.array([0.0]))
    obstacle = np.array([[0.0, 0.0, 0.4]])
    sent: list[tuple[float, float, float]] = []  # (acts at, v, ω)
    acting, t, physics_s, closest = (0.0, 0.0), 0.0, 0.001, math.inf
    for _ in range(int(8.0 * 20)):
        cmd = filter_command(
            float(state.x_m[0]), float(state.y_m[0]), float(state.theta_rad[0]), 2.0, 0.0, None, obstacle, limits
        )
        sent.append((t + dead_s, cmd.v_mps, cmd.omega_radps))
        for _ in range(50):
            while sent and sent[0][0] <= t:
                _, *command = sent.pop(0)
                acting = (command[0], command[1])
            step(state, np.array([acting[0]]), np.array([acting[1]]), physics_s, vehicle)
            t += physics_s
            closest = min(closest, float(np.hypot(state.x_m[0], state.y_m[0] - 0.0)) - 0.4)
    return closest


def test_a_vehicle_that_answers_late_needs_a_gentler_barrier() -> None:
    """The barriers assume a command acts at once (docs/safety.md). ArduRover's acts about 0.1 s late and its
    speed follows 0.25 s after (docs/ardurover.md): at γ = 4 per second (γτ ≈ 1.4) a robot braking at an
    obstacle's barrier at 2 m/s comes nearer than half the separation, and a 0.1 m margin does not cover it;
    with γτ below 1 (γ = 2, docs/ardurover.md's recommendation is 1) every distance is kept."""
    half = 0.25
    assert late_approach(4.0, 0.0, 0.0) >= half, "a vehicle that answers at once: kept at γ = 4"
    assert late_approach(4.0, 0.1, 0.25) < half, "the late vehicle at the default γ: broken"
    assert late_approach(4.0, 0.1, 0.25, margin_m=0.1) < half, "a margin of 0.1 m does not make up for it"
    assert late_approach(2.0, 0.1, 0.25) >= half
    assert late_approach(1.0, 0.1, 0.25) >= half
