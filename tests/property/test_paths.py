"""Every leader path's pose, speed, turn rate and their rates agree with its own motion."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.config import LeaderTable


def paths() -> st.SearchStrategy[LeaderTable]:
    start = st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-3.1, 3.1))
    figure8 = st.builds(
        lambda s, r, v: LeaderTable(path="figure8", start=s, radius_m=r, speed_mps=v, ramp_s=3.0),
        start,
        st.floats(2, 15),
        st.floats(0.3, 2),
    )
    waypoints = st.builds(
        lambda s, loop, v: LeaderTable(
            path="waypoints",
            start=s,
            waypoints=[(s[0] + 8, s[1] + 2), (s[0] + 12, s[1] + 9), (s[0] + 3, s[1] + 11)],
            loop=loop,
            speed_mps=v,
            ramp_s=3.0,
        ),
        start,
        st.booleans(),
        st.floats(0.3, 2),
    )
    circle = st.builds(
        lambda s, r: LeaderTable(path="circle", start=s, radius_m=r, speed_mps=1.0, ramp_s=3.0),
        start,
        st.sampled_from([-6.0, 4.0]),
    )
    return st.one_of(figure8, waypoints, circle)


@settings(max_examples=40, deadline=None)
@given(paths(), st.floats(0.5, 60.0))
def test_path_derivatives_match_finite_differences(table: LeaderTable, t: float) -> None:
    path = table.build()
    h = 1e-4
    before, now, after = path.at(t - h), path.at(t), path.at(t + h)
    vx = (after.x_m - before.x_m) / (2 * h)
    vy = (after.y_m - before.y_m) / (2 * h)
    assert math.hypot(vx, vy) == pytest.approx(now.v_mps, abs=1e-4)
    assert (after.v_mps - before.v_mps) / (2 * h) == pytest.approx(now.dv_mps2, abs=1e-3)
    if now.v_mps > 0.05:
        assert math.remainder(math.atan2(vy, vx) - now.theta_rad, 2 * math.pi) == pytest.approx(0.0, abs=1e-4)
        dtheta = math.remainder(after.theta_rad - before.theta_rad, 2 * math.pi) / (2 * h)
        assert dtheta == pytest.approx(now.omega_radps, abs=1e-3)
        assert (after.omega_radps - before.omega_radps) / (2 * h) == pytest.approx(now.domega_radps2, abs=2e-3)
    kin = now.kinematics()
    ax = (after.x_m - 2 * now.x_m + before.x_m) / h**2
    ay = (after.y_m - 2 * now.y_m + before.y_m) / h**2
    np.testing.assert_allclose(kin.acceleration_mps2, [ax, ay], atol=5e-2)


def test_open_waypoints_stop_on_the_last_point_and_loops_come_back() -> None:
    table = LeaderTable(path="waypoints", start=(0, 0, 0), waypoints=[(10, 0), (10, 10)], speed_mps=1.0, ramp_s=2.0)
    path = table.build()
    end = path.at(1000.0)
    assert (end.x_m, end.y_m, end.v_mps, end.omega_radps) == pytest.approx((10.0, 10.0, 0.0, 0.0), abs=1e-9)
    loop = LeaderTable(
        path="waypoints", start=(0, 0, 0), waypoints=[(10, 0), (10, 10)], loop=True, speed_mps=1.0
    ).build()
    length = loop.length_m  # type: ignore[attr-defined]
    a, b = loop.at(3.0), loop.at(3.0 + length)
    assert (a.x_m, a.y_m, a.theta_rad) == pytest.approx((b.x_m, b.y_m, b.theta_rad), abs=1e-6)


def test_figure8_crosses_itself_at_the_start_and_spans_two_lobes() -> None:
    path = LeaderTable(path="figure8", start=(1.0, 2.0, 0.0), radius_m=5.0, speed_mps=1.0).build()
    length = path.length_m  # type: ignore[attr-defined]
    xs = [path.at(t).x_m for t in np.linspace(0.01, length, 400)]
    assert max(xs) - min(xs) == pytest.approx(4 * 5.0 * math.cos(math.pi / 4) * 1.0, rel=0.35)
    half = path.at(length / 2)
    assert (half.x_m, half.y_m) == pytest.approx((1.0, 2.0), abs=1e-6)
