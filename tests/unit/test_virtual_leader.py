import math

import numpy as np
import pytest

from fleet.core.paths import Circle, Line, SpeedProfile
from fleet.core.virtual_leader import Kinematics, leader_frame, place, pose_of, unicycle_kinematics


def test_a_point_at_rest_keeps_the_fallback_heading_and_does_not_turn() -> None:
    still = Kinematics(np.array([1.0, 2.0]), np.zeros(2), np.array([0.3, -0.1]))
    pose = pose_of(still, fallback_theta_rad=0.7)
    assert float(pose.theta_rad) == 0.7 and float(pose.v_mps) == 0.0 and float(pose.omega_radps) == 0.0


def test_heading_uses_atan2_in_every_quadrant() -> None:
    for theta in (0.3, 2.0, -2.5, -0.4):
        moving = unicycle_kinematics(0.0, 0.0, theta, 1.5, 0.0)
        assert float(pose_of(moving, 0.0).theta_rad) == pytest.approx(theta)


def test_a_constant_transform_translates_the_leaders_motion() -> None:
    leader = unicycle_kinematics(0.0, 0.0, 0.0, 1.0, 0.1)
    f = np.array([[1.0, 0.0], [0.0, 2.0]])
    slot = place(leader, f, np.zeros((2, 2)), np.zeros((2, 2)), np.array([0.0, 2.0]))
    np.testing.assert_allclose(slot.position_m, [0.0, 4.0])
    pose = pose_of(slot, 0.0)
    assert float(pose.v_mps) == pytest.approx(1.0) and float(pose.omega_radps) == pytest.approx(0.1)


def test_leader_frame_turns_the_offset_with_the_heading() -> None:
    g, _, _ = leader_frame(np.eye(2), np.zeros((2, 2)), np.zeros((2, 2)), math.pi / 2, 0.0, 0.0)
    np.testing.assert_allclose(g @ np.array([1.0, 0.0]), [0.0, 1.0], atol=1e-12)


def test_circle_and_line_paths() -> None:
    circle = Circle(0.0, 0.0, 0.0, 10.0, SpeedProfile(1.0))
    quarter = circle.at(10.0 * math.pi / 2)
    assert (quarter.x_m, quarter.y_m) == pytest.approx((10.0, 10.0))
    assert quarter.theta_rad == pytest.approx(math.pi / 2) and quarter.omega_radps == pytest.approx(0.1)
    assert circle.at(-1.0).v_mps == 0.0
    line = Line(1.0, 1.0, math.pi, SpeedProfile(2.0, ramp_s=4.0))
    assert line.at(2.0).v_mps == pytest.approx(1.0) and line.at(2.0).dv_mps2 > 0.0
    assert line.at(10.0).x_m == pytest.approx(1.0 - (2.0 * 2.0 + 2.0 * 6.0))  # ramp covers v·T/2
