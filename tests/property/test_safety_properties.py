"""Laws of the safety filter for every input: barriers and limits kept, pass-through exact, QP exact (vs clarabel)."""

import math

import clarabel
import numpy as np
import qpsolvers
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import sparse

from fleet.core.safety import (
    SafetyLimits,
    barrier_rows,
    filter_command,
    filter_fleet,
    least_violation,
    limit_rows,
    lookahead_points,
    solve_qp_2d,
    to_point_velocity,
)

LIMITS = SafetyLimits(min_separation_m=0.5, max_speed_mps=1.0, max_omega_radps=2.0)

coordinate = st.floats(-3.0, 3.0, allow_nan=False)
heading = st.floats(-math.pi, math.pi, allow_nan=False)
pose = st.tuples(coordinate, coordinate, heading)
command = st.tuples(st.floats(-1.5, 1.5), st.floats(-3.0, 3.0))
obstacle = st.tuples(coordinate, coordinate, st.floats(0.05, 0.8))


def clarabel_qp(a: np.ndarray, b: np.ndarray, u_nom: np.ndarray) -> np.ndarray | None:
    solution = qpsolvers.solve_qp(
        sparse.csc_matrix(np.eye(2)),
        -u_nom,
        sparse.csc_matrix(a),
        b,
        solver="clarabel",
        tol_gap_abs=1e-12,
        tol_gap_rel=1e-12,
    )
    return None if solution is None else np.asarray(solution)


def random_problem(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A feasible 2-D QP: random lines through or around a random feasible point, bounded by a box."""
    rows = int(rng.integers(1, 14))
    inside = rng.uniform(-1, 1, 2)
    a = rng.normal(size=(rows, 2))
    slack = np.where(rng.random(rows) < 0.3, 0.0, rng.exponential(0.5, rows))  # some lines through the point
    if rows > 2 and rng.random() < 0.3:
        a[1] = a[0] * rng.uniform(0.5, 2.0)  # parallel lines
    b = a @ inside + slack
    box_a = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    box_b = np.full(4, 3.0)
    u_nom = rng.normal(scale=2.0, size=2)
    return np.vstack((a, box_a)), np.concatenate((b, box_b)), u_nom


def test_exact_qp_equals_clarabel_on_thousands_of_random_feasible_problems() -> None:
    rng = np.random.default_rng(2017)
    worst = 0.0
    for _ in range(3000):
        a, b, u_nom = random_problem(rng)
        ours = solve_qp_2d(a, b, u_nom)
        theirs = clarabel_qp(a, b, u_nom)
        assert ours is not None and theirs is not None
        worst = max(worst, float(np.max(np.abs(ours - theirs))))
        assert np.all(a @ ours <= b + 1e-8)
    assert worst < 1e-6


def test_exact_qp_reports_an_infeasible_problem() -> None:
    a = np.array([[1.0, 0.0], [-1.0, 0.0]])
    assert solve_qp_2d(a, np.array([-1.0, -1.0]), np.zeros(2)) is None


def test_least_violation_equals_clarabel_lp() -> None:
    rng = np.random.default_rng(12)
    for _ in range(300):
        m = int(rng.integers(1, 10))
        a = rng.normal(size=(m, 2))
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        b = rng.normal(scale=0.5, size=m) - 0.5
        la, lb = limit_rows(np.array(rng.uniform(-3, 3)), LIMITS)
        u, t = least_violation(a, b, la, lb)
        g = np.vstack((np.column_stack((a, -np.ones(m))), np.column_stack((la, np.zeros(4)))))
        h = np.concatenate((b, lb))
        solver = clarabel.DefaultSolver(
            sparse.csc_matrix((3, 3)),
            np.array([0.0, 0.0, 1.0]),
            sparse.csc_matrix(g),
            h,
            [clarabel.NonnegativeConeT(len(h))],
            clarabel.DefaultSettings(),
        )
        result = solver.solve()
        assert abs(result.obj_val - t) < 1e-6
        assert np.max(a @ u - b) <= t + 1e-9 and np.all(la @ u <= lb + 1e-9)


def neighbour_rows(x: float, y: float, theta: float, poses: np.ndarray, obstacles: np.ndarray) -> tuple:
    look = LIMITS.lookahead_m
    point = lookahead_points(np.array(x), np.array(y), np.array(theta), look)
    points = lookahead_points(poses[:, 0], poses[:, 1], poses[:, 2], look).reshape(-1, 2)
    return barrier_rows(point, points, obstacles.reshape(-1, 3), LIMITS)


def neighbour_offsets(me: tuple[float, float, float], poses: np.ndarray) -> np.ndarray:
    look = LIMITS.lookahead_m
    point = lookahead_points(np.array(me[0]), np.array(me[1]), np.array(me[2]), look)
    return point - lookahead_points(poses[:, 0], poses[:, 1], poses[:, 2], look).reshape(-1, 2)


@settings(max_examples=400, deadline=None)
@given(pose, command, st.lists(pose, max_size=8), st.lists(obstacle, max_size=4))
def test_filtered_command_keeps_every_barrier_and_the_limits(
    me: tuple[float, float, float], nominal: tuple[float, float], others: list, obstacles: list
) -> None:
    poses = np.array(others, dtype=float).reshape(-1, 3)
    obs = np.array(obstacles, dtype=float).reshape(-1, 3)
    cmd = filter_command(*me, *nominal, poses, obs, LIMITS)
    a, b = neighbour_rows(*me, poses, obs)
    if not cmd.active:  # passed through: the vehicle's saturation of it keeps every row
        assert (cmd.v_mps, cmd.omega_radps) == nominal
        v = float(np.clip(nominal[0], -1.0, 1.0))
        omega = float(np.clip(nominal[1], -2.0, 2.0))
        assert np.all(a @ to_point_velocity(me[2], v, omega, LIMITS.lookahead_m) <= b)
        return
    assert abs(cmd.v_mps) <= LIMITS.max_speed_mps and abs(cmd.omega_radps) <= LIMITS.max_omega_radps
    u = to_point_velocity(me[2], cmd.v_mps, cmd.omega_radps, LIMITS.lookahead_m)
    if cmd.fallback:  # nothing keeps them all: then no command within the limits violates less
        la, lb = limit_rows(np.array(me[2]), LIMITS)
        live = np.any(a != 0.0, axis=1)
        if not np.all(live):  # a lookahead point on another's: no direction to part in
            assert np.any(np.all(np.isclose(neighbour_offsets(me, poses), 0.0), axis=1))
        wall = live & (np.arange(len(b)) >= len(poses))  # barrier_rows: the neighbours', then the obstacles'
        soft = live & ~wall
        hard_a, hard_b = np.concatenate((la, a[wall])), np.concatenate((lb, b[wall]))
        if wall.any() and soft.any() and solve_qp_2d(hard_a, hard_b, np.zeros(2)) is not None:
            # walls first: the obstacles' rows kept, and no such command violates the neighbours' less
            assert np.all(a[wall] @ u <= b[wall] + 1e-7)
            _, t_star = least_violation(a[soft], b[soft], hard_a, hard_b)
            assert np.max(a[soft] @ u - b[soft]) <= max(t_star, 0.0) + 1e-7
        elif np.any(live):
            _, t_star = least_violation(a[live], b[live], la, lb)
            assert t_star > -1e-9 or not np.all(live)  # infeasible because of the coincident pair alone
            assert np.max(a[live] @ u - b[live]) <= max(t_star, 0.0) + 1e-7
    else:
        assert np.all(a @ u <= b + 1e-8)
        if not cmd.deadlock:  # the nearest such command: clarabel on the same rows and limits
            la, lb = limit_rows(np.array(me[2]), LIMITS)
            u_nom = to_point_velocity(me[2], nominal[0], nominal[1], LIMITS.lookahead_m)
            theirs = clarabel_qp(
                np.vstack((a[np.any(a != 0, axis=1)], la)), np.concatenate((b[np.any(a != 0, axis=1)], lb)), u_nom
            )
            assert theirs is not None
            np.testing.assert_allclose(u, theirs, atol=1e-6)


@settings(max_examples=200, deadline=None)
@given(pose, command, st.lists(st.tuples(st.floats(4.0, 8.0), heading, heading), max_size=6))
def test_nothing_near_leaves_the_command_unchanged_bit_for_bit(
    me: tuple[float, float, float], nominal: tuple[float, float], polar: list
) -> None:
    """Neighbours farther than the smooth sensing radius can never bind: the same float objects come back."""
    poses = np.array([(me[0] + r * math.cos(a), me[1] + r * math.sin(a), h) for r, a, h in polar]).reshape(-1, 3)
    v, omega = nominal
    cmd = filter_command(*me, v, omega, poses, None, LIMITS)
    assert cmd.v_mps is v and cmd.omega_radps is omega
    assert not cmd.active and not cmd.fallback and not cmd.deadlock


@settings(max_examples=100, deadline=None)
@given(st.lists(pose, min_size=2, max_size=12), st.data())
def test_fleet_keeps_the_limits_and_passes_unconstrained_robots_through(states: list, data: st.DataObject) -> None:
    poses = np.array(states, dtype=float)
    nominal = np.array([data.draw(command) for _ in states], dtype=float)
    out = filter_fleet(poses, nominal, LIMITS, 2.5)
    passed = ~out.active
    np.testing.assert_array_equal(out.v_mps[passed], nominal[passed, 0])
    np.testing.assert_array_equal(out.omega_radps[passed], nominal[passed, 1])
    assert np.all(np.abs(out.v_mps[out.active]) <= LIMITS.max_speed_mps)
    assert np.all(np.abs(out.omega_radps[out.active]) <= LIMITS.max_omega_radps)
    # each pair's halves add up: where both keep their rows, ḣ ≥ −γh for the pair
    look = LIMITS.lookahead_m
    p = lookahead_points(poses[:, 0], poses[:, 1], poses[:, 2], look)
    v = np.where(out.active, out.v_mps, np.clip(nominal[:, 0], -1, 1))
    omega = np.where(out.active, out.omega_radps, np.clip(nominal[:, 1], -2, 2))
    u = to_point_velocity(poses[:, 2], v, omega, look)
    for i in range(len(poses)):
        for k in range(i + 1, len(poses)):
            if out.fallback[i] or out.fallback[k] or math.dist(poses[i, :2], poses[k, :2]) > 2.5:
                continue
            d = p[i] - p[k]
            h = d @ d - LIMITS.robot_distance_m**2
            assert 2 * d @ (u[i] - u[k]) >= -LIMITS.gain_per_s * h - 1e-7
