"""Laws of the formation core that must hold for every input, checked with hypothesis."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.core.formation import Formation, Heading, LevelSpec
from fleet.core.hierarchy import LevelShape
from fleet.core.paths import Circle, LeaderState, Line, SpeedProfile
from fleet.core.timeline import FormationCommand
from fleet.core.tracking import (
    Gains,
    characteristic_coefficients,
    control,
    error_dynamics,
    linearisation,
    lyapunov,
    lyapunov_rate,
    routh_hurwitz_stable,
    tracking_error,
)
from fleet.core.transform import TransformParams, decompose, derivatives, matrix
from fleet.core.virtual_leader import Kinematics, UnicyclePose

finite = st.floats(-3.0, 3.0, allow_nan=False)
positive = st.floats(0.2, 3.0)


@st.composite
def transforms(draw: st.DrawFn) -> TransformParams:
    alpha, beta = draw(positive), draw(positive)
    limit = 0.95 * math.sqrt(alpha * beta)
    gamma = draw(st.floats(-limit, limit))
    return TransformParams(draw(st.floats(-3.1, 3.1)), alpha, beta, gamma)


@given(transforms())
def test_decompose_inverts_matrix(params: TransformParams) -> None:
    back = decompose(matrix(params))
    np.testing.assert_allclose(back.as_array(), params.as_array(), atol=1e-9)
    np.testing.assert_allclose(matrix(back), matrix(params), atol=1e-12)


@given(transforms(), st.tuples(finite, finite, finite, finite), st.tuples(finite, finite, finite, finite))
def test_f_derivatives_match_finite_differences(
    p0: TransformParams, rate: tuple[float, ...], accel: tuple[float, ...]
) -> None:
    r, a = np.array(rate), np.array(accel)

    def params_at(t: float) -> TransformParams:
        return TransformParams.from_array(p0.as_array() + r * t + 0.5 * a * t * t)

    h = 1e-4
    f, f1, f2 = derivatives(p0, TransformParams.from_array(r), TransformParams.from_array(a))
    fd1 = (matrix(params_at(h)) - matrix(params_at(-h))) / (2 * h)
    fd2 = (matrix(params_at(h)) - 2 * matrix(params_at(0.0)) + matrix(params_at(-h))) / h**2
    np.testing.assert_allclose(f, matrix(p0), atol=1e-12)
    np.testing.assert_allclose(f1, fd1, atol=1e-6)
    np.testing.assert_allclose(f2, fd2, atol=1e-3)


@st.composite
def moving_formations(draw: st.DrawFn) -> tuple[Formation, object, float]:
    """Five levels (chains and forks inside some), each mid-way through a formation change,
    each in the world frame or the leader's."""
    shapes = [LevelShape(2), LevelShape(3, (0, 1, 1)), LevelShape(1), LevelShape(2, (0, 1)), LevelShape(1)]
    levels = []
    for shape in shapes:
        offsets = tuple((draw(finite), draw(finite)) for _ in range(shape.children))
        frame = draw(st.sampled_from(["world", "leader"]))
        levels.append(LevelSpec(shape, offsets, draw(transforms()), frame))
    formation = Formation(levels)
    t = draw(st.floats(1.0, 20.0))
    for level in range(1, len(shapes) + 1):
        start = t - draw(st.floats(0.1, 3.0))
        formation.timeline(level).add(FormationCommand(start, draw(transforms()), draw(st.floats(3.5, 8.0))))
    speed = draw(st.floats(0.3, 2.0))
    if draw(st.booleans()):
        path = Circle(0.0, 0.0, draw(finite), draw(st.sampled_from([-8.0, 5.0, 12.0])), SpeedProfile(speed, 25.0))
    else:
        path = Line(1.0, -2.0, draw(finite), SpeedProfile(speed, 25.0))
    return formation, path, t


@settings(max_examples=60, deadline=None)
@given(moving_formations())
def test_composed_t_matches_finite_differences_of_position(case: tuple[Formation, object, float]) -> None:
    formation, path, t = case
    h = 1e-4

    def at(s: float):  # type: ignore[no-untyped-def]
        return formation.virtual_leaders(path.at(s), s)  # type: ignore[attr-defined]

    points, poses = at(t)
    before, _ = at(t - h)
    after, _ = at(t + h)
    velocity = (after.position_m - before.position_m) / (2 * h)
    acceleration = (after.position_m - 2 * points.position_m + before.position_m) / h**2
    np.testing.assert_allclose(points.velocity_mps, velocity, atol=2e-5)
    np.testing.assert_allclose(points.acceleration_mps2, acceleration, atol=5e-2)
    speed = np.linalg.norm(velocity, axis=1)
    moving = speed > 1e-2
    np.testing.assert_allclose(poses.v_mps[moving], speed[moving], atol=2e-5)
    heading = np.arctan2(velocity[:, 1], velocity[:, 0])
    # The finite-difference velocity is good to the 2e-5 m/s asserted above, so its heading is good
    # to that over the speed: a slow point (a ramp's first second) gets the looser bound it needs.
    heading_error = np.abs(np.angle(np.exp(1j * (poses.theta_rad - heading))))[moving]
    assert np.all(heading_error <= 1e-6 + 2e-5 / speed[moving]), (heading_error, speed[moving])
    # ω is the rate of the heading of the composed position
    _, poses_after = at(t + h)
    _, poses_before = at(t - h)
    dtheta = np.angle(np.exp(1j * (poses_after.theta_rad - poses_before.theta_rad))) / (2 * h)
    well_moving = speed > 0.2
    np.testing.assert_allclose(poses.omega_radps[well_moving], dtheta[well_moving], atol=2e-3, rtol=1e-3)


@settings(max_examples=40, deadline=None)
@given(
    st.floats(-1.5, 1.5),
    st.floats(-1.5, 1.5),
    st.floats(-2.5, 2.5),
    st.floats(0.0, 2.0),
    st.floats(-0.8, 0.8),
    positive,
    positive,
    positive,
)
def test_lyapunov_never_increases_along_the_closed_loop(
    dx: float, dy: float, dtheta: float, v_ref: float, omega_ref: float, kx: float, ky: float, kt: float
) -> None:
    """Integrate the robot and a unicycle reference finely with C in the loop; V must not grow."""
    gains = Gains(kx, ky, kt)
    robot = np.array([dx, dy, dtheta])
    reference = np.array([0.0, 0.0, 0.0])
    dt = 1e-3
    values = []
    for _ in range(3000):
        target = UnicyclePose(*(np.asarray(v) for v in (reference[0], reference[1], reference[2], v_ref, omega_ref)))
        error = tracking_error(robot[0], robot[1], robot[2], target)
        v, omega = control(error, target, gains)
        values.append(float(lyapunov(error, gains)))
        # V̇ from the error dynamics (5) equals the closed form (11)
        de = error_dynamics(error, v, omega, target)
        vdot = float(error.x_m * de[0] + error.y_m * de[1] + np.sin(error.theta_rad) * de[2] / gains.ky)
        assert vdot <= 1e-12
        assert math.isclose(vdot, float(lyapunov_rate(error, gains)), rel_tol=1e-9, abs_tol=1e-12)
        for state, (lin, ang) in ((robot, (float(v), float(omega))), (reference, (v_ref, omega_ref))):
            mid = state[2] + 0.5 * ang * dt
            state += np.array([lin * math.cos(mid) * dt, lin * math.sin(mid) * dt, ang * dt])
    diffs = np.diff(values)
    assert diffs.max() <= 1e-6, f"V grew by {diffs.max():.2e}"


# Either exactly zero or clearly not: eigenvalues of a barely moving reference sit within
# rounding of the imaginary axis, where no numerical verdict is meaningful.
reference_rate = st.one_of(st.just(0.0), st.floats(0.01, 3.0), st.floats(-3.0, -0.01))


@settings(max_examples=200)
@given(reference_rate, reference_rate, positive, positive, positive)
def test_eigenvalues_agree_with_routh_hurwitz(v: float, omega: float, kx: float, ky: float, kt: float) -> None:
    gains = Gains(kx, ky, kt)
    eigenvalues = np.linalg.eigvals(linearisation(v, omega, gains))
    verdict = routh_hurwitz_stable(*characteristic_coefficients(v, omega, gains))
    assert verdict == bool(eigenvalues.real.max() < 0.0)
    if v == 0.0 and omega == 0.0:
        assert not verdict  # Theorem 2 needs a moving reference
        assert eigenvalues.real.max() == 0.0


@settings(max_examples=40, deadline=None)
@given(moving_formations())
def test_the_fleet_at_once_equals_each_robot_from_its_reference(case: tuple[Formation, object, float]) -> None:
    """`virtual_leaders` (batched, for the simulator) against `slot` (one robot, for an agent)."""
    formation, path, t = case
    leader = path.at(t)  # type: ignore[attr-defined]
    points, poses = formation.virtual_leaders(leader, t)
    heading = Heading(leader.theta_rad, leader.omega_radps, leader.domega_radps2)
    for robot in formation.hierarchy.robots[1:]:
        ref = robot.reference
        reference = Kinematics(points.position_m[ref], points.velocity_mps[ref], points.acceleration_mps2[ref])
        point, pose = formation.slot(robot.number, reference, float(poses.theta_rad[ref]), t, heading)
        np.testing.assert_allclose(point.position_m, points.position_m[robot.number], atol=1e-12)
        np.testing.assert_allclose(point.velocity_mps, points.velocity_mps[robot.number], atol=1e-12)
        np.testing.assert_allclose(point.acceleration_mps2, points.acceleration_mps2[robot.number], atol=1e-12)
        np.testing.assert_allclose(
            [pose.theta_rad, pose.v_mps, pose.omega_radps],
            [poses.theta_rad[robot.number], poses.v_mps[robot.number], poses.omega_radps[robot.number]],
            atol=1e-9,
        )
    np.testing.assert_allclose(
        [poses.theta_rad[0], poses.v_mps[0], poses.omega_radps[0]], [leader.theta_rad, leader.v_mps, leader.omega_radps]
    )


@given(st.floats(-5, 5), st.floats(-5, 5), st.floats(-4, 4), st.floats(-2, 2), st.floats(-2, 2), st.floats(-1, 1))
def test_the_leaders_row_is_its_kinematics(x: float, y: float, theta: float, v: float, omega: float, dv: float) -> None:
    state = LeaderState(x, y, theta, v, omega, dv, 0.0)
    k = state.kinematics()
    np.testing.assert_allclose(
        state.kinematics_row(), np.concatenate([k.position_m, k.velocity_mps, k.acceleration_mps2]), atol=1e-12
    )


def test_a_settled_level_hands_out_its_last_transform_read_only() -> None:
    formation = Formation([LevelSpec(LevelShape(2), ((1.0, 0.0), (0.0, 1.0)), TransformParams())])
    target = TransformParams(0.3, 1.5, 0.8, 0.1)
    formation.timeline(1).add(FormationCommand(1.0, target, 2.0))
    moving = formation.transform_at(1, 2.0)
    assert np.abs(moving[1]).max() > 0.0, "mid-command F must be changing"
    settled = formation.transform_at(1, 5.0)
    again = formation.transform_at(1, 9.0)
    assert all(a is b for a, b in zip(settled, again, strict=True)), "an unchanged F is computed once"
    np.testing.assert_allclose(settled[0], matrix(target), atol=1e-12)
    assert not np.any(settled[1]) and not np.any(settled[2])
    assert not settled[0].flags.writeable
    np.testing.assert_allclose(formation.transform_at(1, 2.0)[0], moving[0])
