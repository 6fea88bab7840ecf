"""The simulated unicycle: exact along arcs, limits obeyed, heading kept in [−π, π)."""

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from fleet.core.unicycle import VehicleLimits, VehicleState, arc, step


@given(
    st.floats(-3, 3), st.floats(-3, 3), st.floats(-3.1, 3.1), st.floats(-2, 2), st.floats(-3, 3), st.floats(0.001, 2.0)
)
def test_arc_ends_on_the_circle_of_radius_v_over_omega(
    x: float, y: float, theta: float, v: float, omega: float, dt: float
) -> None:
    x1, y1, theta1 = (
        float(a[0]) for a in arc(np.array([x]), np.array([y]), np.array([theta]), np.array([v]), np.array([omega]), dt)
    )
    assert math.isclose(theta1, theta + omega * dt, abs_tol=1e-12)
    if abs(omega) > 1e-3:
        r = v / omega
        centre = (x - r * math.sin(theta), y + r * math.cos(theta))
        assert math.isclose(math.hypot(x1 - centre[0], y1 - centre[1]), abs(r), rel_tol=1e-9, abs_tol=1e-9)
        np.testing.assert_allclose(
            [x1, y1], [centre[0] + r * math.sin(theta1), centre[1] - r * math.cos(theta1)], atol=1e-9
        )
    else:  # nearly straight: the chord along the mid-way heading, of length v·dt·sin(h)/h, h = ω·dt/2
        h = 0.5 * omega * dt
        chord = v * dt * (math.sin(h) / h if h != 0.0 else 1.0)
        np.testing.assert_allclose(
            [x1, y1], [x + chord * math.cos(theta + h), y + chord * math.sin(theta + h)], atol=1e-9
        )


def test_one_long_step_equals_many_short_ones() -> None:
    limits = VehicleLimits()
    whole = VehicleState.at(np.array([0.0, 1.0]), np.array([0.0, -1.0]), np.array([0.3, -3.0]))
    pieces = VehicleState.at(whole.x_m, whole.y_m, whole.theta_rad)
    v, omega = np.array([1.2, 0.7]), np.array([0.9, 0.0])
    step(whole, v, omega, 2.0, limits)
    for _ in range(400):
        step(pieces, v, omega, 0.005, limits)
    np.testing.assert_allclose(
        [whole.x_m, whole.y_m, whole.theta_rad], [pieces.x_m, pieces.y_m, pieces.theta_rad], atol=1e-9
    )
    assert np.all((-math.pi <= whole.theta_rad) & (whole.theta_rad < math.pi))


def test_commands_are_limited() -> None:
    state = VehicleState.at(np.zeros(1), np.zeros(1), np.zeros(1))
    step(state, np.array([9.0]), np.array([-9.0]), 0.1, VehicleLimits(max_speed_mps=1.5, max_omega_radps=0.5))
    assert state.v_mps[0] == 1.5 and state.omega_radps[0] == -0.5
