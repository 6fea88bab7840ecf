"""NED ↔ ENU at the MAVLink edge, and every vehicle placed in the one fleet frame of the datum."""

from __future__ import annotations

import math

import pytest

from bridges.mavlink.frames import (
    Datum,
    enu_to_ned,
    forward_speed,
    ned_to_enu,
    omega_to_yaw_rate,
    theta_to_yaw,
    yaw_rate_to_omega,
    yaw_to_theta,
)
from bridges.mavlink.signing import SigningKeyError, resolve_key
from bridges.mavlink.telemetry import PoseTracker
from fleet.core.angles import wrap_pi

DATUM = Datum(-35.363261, 149.165230)
M_PER_DEG = 6_378_137.0 * math.pi / 180.0


def test_positive_omega_left_is_a_negative_mavlink_yaw_rate() -> None:
    assert omega_to_yaw_rate(0.5) == -0.5
    assert omega_to_yaw_rate(-0.2) == 0.2
    assert yaw_rate_to_omega(omega_to_yaw_rate(0.3)) == 0.3


@pytest.mark.parametrize(
    ("yaw_ned", "theta_enu"),
    [
        (0.0, math.pi / 2),
        (math.pi / 2, 0.0),
        (math.pi, -math.pi / 2),
        (-math.pi / 2, -math.pi),
        (math.pi / 4, math.pi / 4),
    ],
)
def test_headings_convert_both_ways(yaw_ned: float, theta_enu: float) -> None:
    """North (yaw 0) is θ = π/2, east (yaw π/2) is θ = 0, west is ±π."""
    assert abs(wrap_pi(yaw_to_theta(yaw_ned) - theta_enu)) < 1e-12
    assert abs(wrap_pi(theta_to_yaw(theta_enu) - yaw_ned)) < 1e-12
    for k in range(-3, 4):
        theta = yaw_to_theta(yaw_ned + 2 * math.pi * k)
        assert -math.pi <= theta < math.pi


def test_positions_convert_both_ways() -> None:
    assert ned_to_enu(3.0, 4.0) == (4.0, 3.0)  # 3 m north, 4 m east: x = 4 east, y = 3 north
    assert enu_to_ned(*ned_to_enu(-1.5, 2.5)) == (-1.5, 2.5)


def test_forward_speed_is_the_velocity_on_the_heading() -> None:
    assert forward_speed(1.0, 0.0, 0.0) == pytest.approx(1.0)
    assert forward_speed(0.0, 2.0, math.pi / 2) == pytest.approx(2.0)
    assert forward_speed(1.0, 0.0, math.pi) == pytest.approx(-1.0)  # reversing


def test_datum_places_geodetic_points_in_metres_and_back() -> None:
    assert DATUM.to_enu(*(DATUM.lat_deg, DATUM.lon_deg)) == (0.0, 0.0)
    lat, lon = DATUM.lat_deg + 1e-4, DATUM.lon_deg + 1e-4
    east, north = DATUM.to_enu(lat, lon)
    assert north == pytest.approx(1e-4 * M_PER_DEG)
    assert east == pytest.approx(1e-4 * M_PER_DEG * math.cos(math.radians(DATUM.lat_deg)))
    assert DATUM.to_geodetic(east, north) == pytest.approx((lat, lon), abs=1e-12)
    x, y = 37.5, -12.25
    assert DATUM.to_enu(*DATUM.to_geodetic(x, y)) == pytest.approx((x, y), abs=1e-6)


def test_two_vehicles_with_different_origins_land_in_one_fleet_frame() -> None:
    """Both stand at the same spot, 10 m east and 5 m north of the datum; each reports it from its
    own GPS origin, and both trackers put it at (10, 5)."""
    spot = DATUM.to_geodetic(10.0, 5.0)
    origin_a = DATUM.to_geodetic(0.0, 0.0)
    origin_b = DATUM.to_geodetic(-20.0, 30.0)
    poses = []
    for origin in (origin_a, origin_b):
        tracker = PoseTracker(DATUM)
        tracker.on_attitude(1.0, 0.0, 0.0)
        tracker.on_origin(*origin)
        ox, oy = DATUM.to_enu(*origin)
        north, east = 5.0 - oy, 10.0 - ox  # what LOCAL_POSITION_NED says
        tracker.on_local_position(1.0, north, east, 1.0, 0.0)
        tracker.on_global_position(1.0, *spot, 1.0, 0.0)  # ignored: the local solution is preferred
        pose = tracker.pose()
        assert pose is not None and tracker.source == "local"
        poses.append(pose)
    for pose in poses:
        assert (pose.x_m, pose.y_m) == pytest.approx((10.0, 5.0), abs=1e-6)
        assert pose.theta_rad == pytest.approx(math.pi / 2)  # facing north
        assert pose.v_mps == pytest.approx(1.0)  # 1 m/s north, on the heading


def test_without_origin_the_global_position_places_the_vehicle() -> None:
    tracker = PoseTracker(DATUM)
    tracker.on_global_position(1.0, *DATUM.to_geodetic(3.0, 4.0), 0.0, 0.0)
    assert tracker.pose() is None  # no heading yet
    tracker.on_attitude(1.0, math.pi / 2, 0.2)  # facing east, turning clockwise
    tracker.on_local_position(1.1, 0.0, 0.0, 0.0, 0.0)  # no origin: cannot be placed
    tracker.on_global_position(1.2, *DATUM.to_geodetic(3.0, 4.0), 0.0, 0.5)
    pose = tracker.pose()
    assert pose is not None and tracker.source == "global"
    assert (pose.t_s, pose.x_m, pose.y_m) == pytest.approx((1.2, 3.0, 4.0), abs=1e-6)
    assert pose.theta_rad == pytest.approx(0.0)
    assert pose.omega_radps == pytest.approx(-0.2)
    assert pose.v_mps == pytest.approx(0.5)


def test_signing_key_from_config_or_environment() -> None:
    key = "ab" * 32
    assert resolve_key(key, {}) == bytes.fromhex(key)
    assert resolve_key(None, {"FLEET_MAVLINK_SIGNING_KEY": "cd" * 32}) == bytes.fromhex("cd" * 32)
    assert resolve_key(key, {"FLEET_MAVLINK_SIGNING_KEY": "cd" * 32}) == bytes.fromhex(key)
    assert resolve_key(None, {"FLEET_MAVLINK_SIGNING_KEY": ""}) is None
    with pytest.raises(SigningKeyError, match="FLEET_MAVLINK_SIGNING_KEY"):
        resolve_key(None, {"FLEET_MAVLINK_SIGNING_KEY": "xyz"})


def test_a_moving_vehicle_reports_its_course_apart_from_its_heading() -> None:
    tracker = PoseTracker(DATUM)
    tracker.on_origin(*DATUM.to_geodetic(0.0, 0.0))
    tracker.on_attitude(1.0, 0.0, 0.0)  # facing north
    tracker.on_local_position(1.0, 0.0, 0.0, 1.0, 0.05)  # moving north and a little east: a slip to the right
    pose = tracker.pose()
    assert pose is not None and pose.course_rad == pytest.approx(math.pi / 2 - math.atan2(0.05, 1.0))
    tracker.on_local_position(1.1, 0.0, 0.0, -1.0, -0.05)  # reversing: its course is the way it faces, slipped
    pose = tracker.pose()
    assert pose is not None and pose.v_mps < 0.0 and pose.course_rad == pytest.approx(math.pi / 2 - 0.05, abs=1e-3)
    tracker.on_local_position(1.2, 0.0, 0.0, 0.05, 0.1)  # too slow for the velocity to say where it goes
    pose = tracker.pose()
    assert pose is not None and pose.course_rad is None
