"""One robot's plain-float paths (an agent's period) give the batched core's results within 1e-12."""

import functools
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.config import FleetConfig, parse_config
from fleet.contract.wire import Reference
from fleet.core.steering import RestPolicy, steer, steer_one
from fleet.core.tracking import Gains
from fleet.core.unicycle import VehicleLimits, VehicleState, arc, arc_one, step
from fleet.core.virtual_leader import Kinematics, UnicyclePose, place, place_one, pose_of, pose_of_one
from fleet.runtime.references import ReferenceSource, heading_of, kinematics_of

TOLERANCE = 1e-12
coordinate = st.floats(-50.0, 50.0, allow_nan=False)
angle = st.floats(-10.0, 10.0, allow_nan=False)
speed = st.floats(-3.0, 3.0, allow_nan=False)
# Speeds near the rest thresholds and exact zeros, where the laws switch.
small = st.one_of(st.just(0.0), st.floats(-2e-3, 2e-3, allow_nan=False), speed)


def close(a: float, b: float) -> bool:
    return abs(a - b) <= TOLERANCE * max(1.0, abs(b))


@given(coordinate, coordinate, angle, speed, small, st.floats(0.0, 0.5))
def test_arc_one_is_arc(x: float, y: float, theta: float, v: float, omega: float, dt: float) -> None:
    batched = arc(np.array([x]), np.array([y]), np.array([theta]), np.array([v]), np.array([omega]), dt)
    for one, many in zip(arc_one(x, y, theta, v, omega, dt), batched, strict=True):
        assert close(one, float(many[0]))


@settings(max_examples=300)
@given(
    coordinate,
    coordinate,
    angle,
    st.floats(-0.5, 0.5),
    st.floats(-0.5, 0.5),
    angle,
    small,
    small,
    st.sampled_from(["park", "hold"]),
)
def test_steer_one_is_steer(
    x: float, y: float, theta: float, dx: float, dy: float, ref_theta: float, v: float, omega: float, policy: str
) -> None:
    gains, rest = Gains(1.3, 0.7, 2.1), RestPolicy(policy=policy)  # type: ignore[arg-type]
    reference = (x + dx, y + dy, ref_theta, v, omega)
    batched = steer(x, y, theta, UnicyclePose(*(np.asarray(r) for r in reference)), gains, rest)
    one = steer_one(x, y, theta, reference, gains, rest)
    if policy == "park" and abs(v) < 1e-3 and abs(omega) < 1e-3:
        # The polar law's angles are wrapped into [−π, π): at the seam itself the two wraps may
        # land on either side; away from it they agree.
        line = math.atan2(dy, dx)
        for a in (line - theta, line - ref_theta):
            if abs(abs(math.remainder(a, 2 * math.pi)) - math.pi) < 1e-9:
                return
    for a, b in zip(one, batched, strict=True):
        assert close(a, float(b))


@given(st.lists(st.floats(-3.0, 3.0, allow_nan=False), min_size=20, max_size=20), angle)
def test_place_and_pose_of_one_are_the_batched_ones(values: list[float], fallback: float) -> None:
    centre = tuple(values[0:6])
    f, f_dot, f_ddot = (np.array(values[6 + 4 * k : 10 + 4 * k]).reshape(2, 2) for k in range(3))
    offset = (values[18], values[19])
    point = place(Kinematics(*(np.array(centre[k : k + 2]) for k in (0, 2, 4))), f, f_dot, f_ddot, np.array(offset))
    one = place_one(centre, tuple(map(tuple, f)), tuple(map(tuple, f_dot)), tuple(map(tuple, f_ddot)), offset)  # type: ignore[arg-type]
    flat = np.concatenate([point.position_m, point.velocity_mps, point.acceleration_mps2])
    assert all(close(a, float(b)) for a, b in zip(one, flat, strict=True))
    pose = pose_of(point, fallback)
    for a, b in zip(
        pose_of_one(one, fallback), (pose.x_m, pose.y_m, pose.theta_rad, pose.v_mps, pose.omega_radps), strict=True
    ):
        assert close(a, float(b))


EXAMPLE1 = open("configs/example1.toml").read()


@functools.cache
def example1(frame: str, reference: str) -> FleetConfig:
    """Example 1 with both levels in `frame` and on `reference`."""
    text = EXAMPLE1.replace("gamma = 0.0 }\n\n[", f'gamma = 0.0 }}\nframe = "{frame}"\nreference = "{reference}"\n\n[')
    return parse_config(text, base_dir="configs")


@settings(max_examples=40, deadline=None)
@given(
    st.sampled_from(["world", "leader"]),
    st.sampled_from(["virtual", "actual"]),
    st.lists(st.floats(-2.0, 2.0, allow_nan=False), min_size=12, max_size=12),
    st.floats(0.0, 0.45),
    st.booleans(),
)
def test_a_followers_chain_is_formation_slot_level_by_level(
    frame: str, reference: str, v: list[float], age_s: float, measured: bool
) -> None:
    """ReferenceSource.choose (plain floats) against Formation.slot applied level by level."""
    config = example1(frame, reference)
    formation = config.formation()
    t0 = 1.7e9
    for robot in config.hierarchy.robots[1:]:
        source = ReferenceSource(formation, robot.number, 0.5)
        message = Reference(
            t=t0, x=v[0], y=v[1], vx=v[2], vy=v[3], ax=v[4], ay=v[5], theta=v[6], v=abs(v[7]), omega=v[8],
            leader_theta=v[9], leader_omega=v[10], leader_domega=v[11],
        )  # fmt: skip
        top = source.ancestors[-1]  # from the farthest ancestor: every level of the chain is applied
        source.offer(top, message, t0)
        now = t0 + age_s
        actual = np.array([v[0] + 0.3, v[1] - 0.2]) if measured else None
        chosen = source.choose(now, actual)
        assert chosen is not None and chosen.source == top
        dt = now - message.t
        point, heading, theta = kinematics_of(message).extrapolated(dt), heading_of(message, dt), message.theta
        for node in source._paths[top][1:]:
            use = actual if node == robot.number and top == source.parent else None
            point, pose = formation.slot(node, point, theta, now, heading, use)
            theta = float(pose.theta_rad)
        expected = [*point.position_m, *point.velocity_mps, *point.acceleration_mps2]
        got = [*chosen.point.position_m, *chosen.point.velocity_mps, *chosen.point.acceleration_mps2]
        assert all(close(float(a), float(b)) for a, b in zip(got, expected, strict=True))
        for field in ("x_m", "y_m", "theta_rad", "v_mps", "omega_radps"):
            assert close(float(getattr(chosen.pose, field)), float(getattr(pose, field)))


@given(
    st.lists(st.floats(-5.0, 5.0, allow_nan=False), min_size=7, max_size=7),
    st.floats(0.001, 0.3),
    st.sampled_from([VehicleLimits(), VehicleLimits(1.0, 1.5, 2.0, 0.3), VehicleLimits(0.5, 0.5, float("inf"), 0.1)]),
)
def test_stepping_one_vehicle_is_stepping_it_in_a_batch(values: list[float], dt: float, limits: VehicleLimits) -> None:
    x, y, theta, v, omega, v_cmd, omega_cmd = values
    one = VehicleState.at(np.array([x]), np.array([y]), np.array([theta]))
    many = VehicleState.at(np.array([x, 0.0]), np.array([y, 0.0]), np.array([theta, 0.0]))
    one.v_mps, one.omega_radps = np.array([v]), np.array([omega])
    many.v_mps, many.omega_radps = np.array([v, 0.0]), np.array([omega, 0.0])
    step(one, np.array([v_cmd]), np.array([omega_cmd]), dt, limits)
    step(many, np.array([v_cmd, 0.0]), np.array([omega_cmd, 0.0]), dt, limits)
    for field in ("x_m", "y_m", "theta_rad", "v_mps", "omega_radps"):
        assert close(float(getattr(one, field)[0]), float(getattr(many, field)[0]))
        assert getattr(one, field).shape == (1,)
