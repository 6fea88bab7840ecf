"""The robots' reciprocal rule: each pair's ū from the same two published poses, δ from the config."""

from __future__ import annotations

import math

import pytest
from small_fleet import small_fleet_toml

from fleet.config import parse_config
from fleet.contract.keys import Keys
from fleet.contract.wire import Pose, encode
from fleet.core.hierarchy import LEADER
from fleet.core.safety import velocity_agreement_mps
from fleet.runtime.link import Counters
from fleet.runtime.safety_layer import RECIPROCAL_AGE_GAP_PERIODS, Neighbourhood, SafetyLayer

MEM = small_fleet_toml(rate_hz=50.0)
T0 = 1.8e9
KEYS = Keys("mem")


def pose(t: float, x: float, y: float, theta: float = 0.0, v: float = 0.0) -> bytes:
    return encode(Pose(t=t, x=x, y=y, theta=theta, v=v, omega=0.0))


def layer(extra: str = "") -> SafetyLayer:
    config = parse_config(MEM + extra)
    return SafetyLayer(config, 1, Neighbourhood(config, Counters()))


def follow(safety: SafetyLayer, published_v_mps: float, leader_t: float = T0) -> tuple[float, float]:
    """Robot 1 at 0.9 m behind the leader, both heading +x; the leader's last pose at 1 m/s; robot 1 has
    published its own at `published_v_mps` and asks for 1.2 m/s (its bridge reads it standing)."""
    safety.share(pose(T0, 0.0, 0.0, v=published_v_mps), 0.0, 0.0)
    safety.neighbourhood.offer_pose(KEYS.pose(LEADER), pose(leader_t, 0.9, 0.0, v=1.0), T0)
    return safety.filter(T0, 0.0, 0.0, 0.0, 1.2, 0.0)


def test_a_robot_following_a_neighbour_ahead_is_not_slowed_when_both_have_published_their_motion() -> None:
    """ū from both published poses (1 m/s each): closing at 0.2 m/s is allowed. The plain halves allow about
    γh/(4ρ) = 0.36 m/s absolute at 0.9 m, so they brake the robot below the leader's speed."""
    reciprocal, plain = layer(), layer("[safety]\nreciprocal = false\n")
    assert follow(reciprocal, 1.0) == (1.2, 0.0) and not reciprocal.active
    v_mps, _ = follow(plain, 1.0)
    assert plain.active and v_mps < 0.4


def test_the_robots_own_side_is_the_pose_it_published_not_its_bridge_reading() -> None:
    """Published standing: ū = (0 + 1)/2 along the pair; the filter lets it close at ū·n + γh/(4ρ) − δ only."""
    safety = layer()
    v_mps, _ = follow(safety, 0.0)
    h = 0.9**2 - safety.limits.robot_distance_m**2
    allowed = 0.5 + safety.limits.gain_per_s * h / (4.0 * 0.9) - safety.limits.agreement_mps
    assert safety.active and v_mps == pytest.approx(allowed, abs=1e-9)


def test_a_pair_whose_poses_are_too_far_apart_in_time_takes_the_plain_halves() -> None:
    gap_s = RECIPROCAL_AGE_GAP_PERIODS * 0.02
    near, apart, plain = layer(), layer(), layer("[safety]\nreciprocal = false\n")
    assert follow(near, 1.0, leader_t=T0 - 0.9 * gap_s) == (1.2, 0.0)
    assert follow(apart, 1.0, leader_t=T0 - 1.1 * gap_s) == follow(plain, 1.0, leader_t=T0 - 1.1 * gap_s)
    assert apart.active


def test_delta_is_the_configs_or_derived_from_the_limits_and_the_period() -> None:
    derived = layer().limits
    assert derived.reciprocal
    assert derived.agreement_mps == velocity_agreement_mps(derived, 0.02) == math.hypot(2.0, 0.2) * 2.0 * 0.02
    assert layer("[safety]\nvelocity_agreement_mps = 0.3\n").limits.agreement_mps == 0.3


def test_an_unreadable_published_payload_leaves_the_plain_halves() -> None:
    safety, plain = layer(), layer("[safety]\nreciprocal = false\n")
    follow(safety, 1.0)
    safety.share(b"\xc1", 0.0, 0.0)  # not msgpack
    assert safety.published is None
    assert safety.filter(T0, 0.0, 0.0, 0.0, 1.2, 0.0) == follow(plain, 1.0)
