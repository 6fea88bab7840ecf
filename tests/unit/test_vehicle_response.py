"""The control step's trim and lead for a real vehicle (fleet.runtime.vehicle_response), on a closed loop:
the law C drives a unicycle whose position moves 3 % faster and turns 3 % faster than commanded, as
ArduRover's estimate does (docs/ardurover.md), round a 15 m circle at 0.8 m/s."""

from __future__ import annotations

import math

import pytest

from fleet.core.steering import RestPolicy, steer_one
from fleet.core.tracking import Gains
from fleet.core.unicycle import arc_one
from fleet.runtime.vehicle_response import VehicleResponse

RADIUS_M, SPEED_MPS, PERIOD_S = 15.0, 0.8, 0.05


def circle(t_s: float) -> tuple[float, float, float, float, float]:
    a = SPEED_MPS / RADIUS_M * t_s
    return RADIUS_M * math.sin(a), RADIUS_M * (1.0 - math.cos(a)), a, SPEED_MPS, SPEED_MPS / RADIUS_M


def run(response: VehicleResponse, gain: float = 1.03, seconds: float = 60.0) -> float:
    """The distance from the slot at the end, the vehicle starting on it."""
    x, y, theta = 0.0, 0.0, 0.0
    gains, rest = Gains(1.0, 1.0, 1.0), RestPolicy()
    t = 0.0
    for _ in range(round(seconds / PERIOD_S)):
        reference = circle(t)
        v, omega, _ = steer_one(x, y, theta, reference, gains, rest)
        trim_v, trim_omega = response.trim(t, (x, y, theta), reference, learn=True)
        x, y, theta = arc_one(x, y, theta, gain * (v + trim_v), gain * (omega + trim_omega), PERIOD_S)
        t += PERIOD_S
    rx, ry, *_ = circle(t)
    return math.hypot(x - rx, y - ry)


def test_off_by_default_leaves_the_law_alone() -> None:
    response = VehicleResponse(0.0, 0.0, 2.0, 2.0)
    assert response.trim(0.0, (0.0, 0.0, 0.0), circle(0.0), learn=True) == (0.0, 0.0)
    assert response.trim(1.0, (0.5, 0.5, 0.0), circle(1.0), learn=True) == (0.0, 0.0)
    assert response.ahead(circle(2.0), None) == circle(2.0)
    assert run(response, gain=1.0) < 1e-6, "an ideal vehicle tracks exactly, as the paper's law does"


def test_a_vehicle_faster_than_commanded_settles_off_its_slot_and_the_trim_takes_it_back() -> None:
    biased = run(VehicleResponse(0.0, 0.0, 2.0, 2.0))
    trimmed = run(VehicleResponse(5.0, 0.0, 2.0, 2.0))
    assert biased > 0.015, f"3 % faster: a bias of centimetres, as on ArduRover ({biased:.4f} m)"
    assert trimmed < 0.1 * biased, f"the trim takes it to a tenth ({trimmed:.4f} m against {biased:.4f} m)"


def test_the_trim_is_bounded_and_learns_only_when_told() -> None:
    response = VehicleResponse(1.0, 0.0, 2.0, 2.0)
    for k in range(200):  # a robot 1 m behind its slot for 20 s
        response.trim(0.1 * k, (-1.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0, 0.0), learn=True)
    assert response.v_mps == pytest.approx(0.2), "at most a tenth of the speed limit"
    frozen = response.v_mps
    response.trim(21.0, (-5.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0, 0.0), learn=False)
    assert response.v_mps == frozen


def test_lead_carries_the_reference_along_its_arc_or_at_its_acceleration() -> None:
    response = VehicleResponse(0.0, 0.5, 2.0, 2.0)
    x, y, theta, v, omega = response.ahead(circle(10.0), None)
    assert (x, y, theta) == pytest.approx(circle(10.5)[:3], abs=1e-9) and (v, omega) == circle(10.0)[3:]
    # a point speeding up along x and turning left: 1 m/s, 0.4 m/s² ahead and 0.2 m/s² to the left
    x, y, theta, v, omega = response.ahead((0.0, 0.0, 0.0, 1.0, 0.0), (1.0, 0.0, 0.4, 0.2))
    assert (x, y) == pytest.approx((0.55, 0.025)) and v == pytest.approx(math.hypot(1.2, 0.1))
    assert theta == pytest.approx(math.atan2(0.1, 1.2))
    assert omega == pytest.approx((1.2 * 0.2 - 0.1 * 0.4) / (1.2**2 + 0.1**2))


def test_the_trim_learns_nothing_while_its_reference_speeds_up_and_scales_with_the_gains() -> None:
    """A formation change's transient is no steady mismatch: learnt, it biased the robots for seconds after."""
    response = VehicleResponse(1.0, 0.0, 2.0, 2.0)
    for k in range(20):  # the reference speeds up at 0.5 m/s², the robot 1 m behind
        response.trim(0.1 * k, (-1.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0 + 0.05 * k, 0.0), learn=True)
    assert response.v_mps == 0.0
    stiff = VehicleResponse(1.0, 0.0, 2.0, 2.0, gains=Gains(2.0, 1.0, 1.0))
    plain = VehicleResponse(1.0, 0.0, 2.0, 2.0)
    for k in range(3):  # steady now: 0.1 m behind for 0.2 s
        for trimmed in (stiff, plain):
            trimmed.trim(0.1 * k, (-0.1, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0, 0.0), learn=True)
    assert stiff.v_mps == pytest.approx(2.0 * plain.v_mps) and plain.v_mps == pytest.approx(0.02)
