"""The SITL rover's pure autopilot on virtual time: modes, arming, GUIDED targets, the 3 s stop."""

from __future__ import annotations

import math

import pytest

from sim.autopilot import (
    FORCE_MAGIC,
    IGNORE_VY,
    TARGET_TIMEOUT_S,
    VELOCITY_AND_YAW_RATE_MASK,
    Frame,
    Mode,
    Result,
    RoverAutopilot,
    RoverSettings,
)

SETTINGS = RoverSettings(
    max_speed_mps=2.0, max_omega_radps=2.0, max_accel_mps2=100.0, time_constant_s=0.0, physics_hz=200.0, ekf_ready_s=0.0
)


def guided_armed(
    settings: RoverSettings = SETTINGS, pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> RoverAutopilot:
    ap = RoverAutopilot(pose, settings, now_s=0.0)
    assert ap.set_mode(Mode.GUIDED, 0.0) == Result.ACCEPTED
    assert ap.arm(0.0) == Result.ACCEPTED
    return ap


def drive(
    ap: RoverAutopilot, v_mps: float, yaw_rate_ned: float, start_s: float, end_s: float, period_s: float = 0.1
) -> None:
    for k in range(round((end_s - start_s) / period_s)):
        t = start_s + k * period_s
        ap.set_position_target(t, Frame.BODY_NED, VELOCITY_AND_YAW_RATE_MASK, v_mps, 0.0, 0.0, yaw_rate_ned)
        ap.advance(t + period_s)


def test_starts_disarmed_in_manual_and_holds_still() -> None:
    ap = RoverAutopilot((1.0, 2.0, 0.5), SETTINGS, now_s=10.0)
    assert (ap.mode, ap.armed) == (Mode.MANUAL, False)
    ap.advance(20.0)
    assert ap.pose_enu == pytest.approx((1.0, 2.0, 0.5))


def test_arming_refused_during_prearm_delay_unless_forced() -> None:
    ap = RoverAutopilot((0.0, 0.0, 0.0), RoverSettings(prearm_delay_s=5.0, ekf_ready_s=0.0), now_s=100.0)
    assert ap.arm(101.0) == Result.FAILED
    texts = ap.drain_texts()
    assert texts and texts[0].text.startswith("PreArm: ")
    assert not ap.armed
    assert ap.arm(105.5) == Result.ACCEPTED and ap.armed
    assert ap.disarm(106.0) == Result.ACCEPTED and not ap.armed

    forced = RoverAutopilot((0.0, 0.0, 0.0), RoverSettings(prearm_delay_s=5.0, ekf_ready_s=0.0), now_s=0.0)
    assert forced.arm(0.1, force=True) == Result.ACCEPTED and forced.armed
    assert FORCE_MAGIC == 21196


def test_modes() -> None:
    ap = RoverAutopilot((0.0, 0.0, 0.0), SETTINGS, now_s=0.0)
    assert ap.set_mode(Mode.HOLD, 0.0) == Result.ACCEPTED and ap.mode == Mode.HOLD
    assert ap.set_mode(Mode.GUIDED, 0.0) == Result.ACCEPTED and ap.mode == Mode.GUIDED
    assert ap.set_mode(Mode.AUTO, 0.0) == Result.FAILED and ap.mode == Mode.GUIDED  # not simulated
    assert ap.set_mode(99, 0.0) == Result.FAILED
    assert [t.text for t in ap.drain_texts()] == ["Flight mode change failed", "No such mode 99"]


def test_targets_ignored_unless_armed_in_guided() -> None:
    ap = RoverAutopilot((0.0, 0.0, 0.0), SETTINGS, now_s=0.0)
    ap.set_mode(Mode.GUIDED, 0.0)
    assert not ap.set_position_target(0.0, Frame.BODY_NED, VELOCITY_AND_YAW_RATE_MASK, 1.0, 0.0, 0.0, 0.0)  # disarmed
    ap.set_mode(Mode.HOLD, 0.0)
    ap.arm(0.0)
    assert not ap.set_position_target(0.0, Frame.BODY_NED, VELOCITY_AND_YAW_RATE_MASK, 1.0, 0.0, 0.0, 0.0)  # HOLD
    drive(ap, 1.0, 0.0, 0.0, 2.0)
    assert ap.pose_enu == pytest.approx((0.0, 0.0, 0.0))


def test_straight_line_at_capped_speed() -> None:
    ap = guided_armed()
    drive(ap, 5.0, 0.0, 0.0, 2.0)  # asked 5 m/s, WP_SPEED is 2
    x, y, theta = ap.pose_enu
    assert x == pytest.approx(4.0, abs=0.05) and y == pytest.approx(0.0, abs=1e-9) and theta == pytest.approx(0.0)


def test_positive_yaw_rate_turns_clockwise_on_an_arc_of_radius_v_over_omega() -> None:
    ap = guided_armed()  # facing east (ENU θ = 0)
    v, yaw_rate = 1.0, 0.5  # NED yaw rate: clockwise seen from above
    drive(ap, v, yaw_rate, 0.0, math.pi / yaw_rate / 2.0, period_s=0.05)  # a quarter turn
    x, y, theta = ap.pose_enu
    radius = v / yaw_rate
    assert theta == pytest.approx(-math.pi / 2.0, abs=0.05)  # now facing south
    assert x == pytest.approx(radius, abs=0.1) and y == pytest.approx(-radius, abs=0.1)  # east, then south
    assert ap.omega_radps == pytest.approx(-yaw_rate)


def test_negative_vx_reverses() -> None:
    ap = guided_armed()
    drive(ap, -1.0, 0.0, 0.0, 1.0)
    assert ap.pose_enu[0] == pytest.approx(-1.0, abs=0.05)


def test_type_masks_like_rover() -> None:
    ap = guided_armed()
    # the vy-ignore bit drops the velocity: only the turn rate is kept
    assert ap.set_position_target(0.0, Frame.BODY_NED, VELOCITY_AND_YAW_RATE_MASK | IGNORE_VY, 1.0, 0.0, 0.0, 0.3)
    assert ap.target is not None and ap.target.speed_mps == 0.0 and ap.target.omega_radps == pytest.approx(-0.3)
    # every acceleration-ignore bit clear: rejected, the old target stays
    assert not ap.set_position_target(0.0, Frame.BODY_NED, VELOCITY_AND_YAW_RATE_MASK & ~0x1C0, 1.0, 0.0, 0.0, 0.0)
    assert ap.target.omega_radps == pytest.approx(-0.3)
    # a frame Rover does not take
    assert not ap.set_position_target(0.0, 6, VELOCITY_AND_YAW_RATE_MASK, 1.0, 0.0, 0.0, 0.0)


def test_target_timeout_stops_after_3_s_and_says_so_once() -> None:
    ap = guided_armed()
    drive(ap, 1.0, 0.0, 0.0, 1.0)
    ap.drain_texts()
    last_target_s = 0.9
    ap.advance(last_target_s + TARGET_TIMEOUT_S - 0.1)
    assert ap.target is not None and ap.speed_mps == pytest.approx(1.0)
    ap.advance(last_target_s + TARGET_TIMEOUT_S + 0.1)
    assert ap.target is None and ap.speed_mps == pytest.approx(0.0)
    x_stop = ap.pose_enu[0]
    ap.advance(20.0)
    assert ap.pose_enu[0] == pytest.approx(x_stop)
    assert [t.text for t in ap.drain_texts()] == ["target not received last 3secs, stopping"]


def test_disarm_or_hold_stops_and_forgets_the_target() -> None:
    ap = guided_armed()
    drive(ap, 1.0, 0.0, 0.0, 1.0)
    ap.set_mode(Mode.HOLD, 1.0)
    ap.advance(2.0)
    assert ap.speed_mps == pytest.approx(0.0) and ap.target is None
    ap.set_mode(Mode.GUIDED, 2.0)
    drive(ap, 1.0, 0.0, 2.0, 3.0)
    ap.disarm(3.0)
    ap.advance(4.0)
    assert ap.speed_mps == pytest.approx(0.0) and ap.target is None


def test_first_order_response_and_accel_limit_come_from_sim_vehicle() -> None:
    ap = guided_armed(
        RoverSettings(max_speed_mps=2.0, max_accel_mps2=1.0, time_constant_s=0.0, physics_hz=100.0, ekf_ready_s=0.0)
    )
    drive(ap, 2.0, 0.0, 0.0, 1.0, period_s=0.01)
    assert ap.speed_mps == pytest.approx(1.0, abs=0.02)  # 1 m/s² for 1 s


def test_heading_target_from_velocity_only() -> None:
    ap = guided_armed()
    ignore_yaw_and_rate = 0x0C00 | 0x0007 | 0x0020 | 0x01C0
    t = 0.0
    while t < 5.0:  # a velocity pointing north (NED x) in the local frame: turn to it
        ap.set_position_target(t, Frame.LOCAL_NED, ignore_yaw_and_rate, 1.0, 0.0, 0.0, 0.0)
        t += 0.05
        ap.advance(t)
    assert ap.pose_enu[2] == pytest.approx(math.pi / 2.0, abs=0.05)


def test_set_limits_from_params() -> None:
    ap = guided_armed()
    ap.set_limits(max_speed_mps=0.5)
    drive(ap, 2.0, 0.0, 0.0, 2.0)
    assert ap.speed_mps == pytest.approx(0.5)


def test_settings_reject_nonsense() -> None:
    with pytest.raises(ValueError, match="physics_hz"):
        RoverSettings(physics_hz=0.0)


def test_a_mode_taken_while_initialising_is_replaced_by_manual_when_the_start_up_ends() -> None:
    """ArduRover 4.7 SITL, measured (docs/ardurover.md): INITIALISING for 2.3 s from its first connection,
    a DO_SET_MODE GUIDED then accepted, and MANUAL (INITIAL_MODE) set over it when the start-up ends;
    arming is refused until then, and allowed in MANUAL after, where no velocity target counts."""
    settings = RoverSettings(ekf_ready_s=0.0, init_s=2.3)
    ap = RoverAutopilot((0.0, 0.0, 0.0), settings, now_s=0.0)
    ap.boot(5.0)  # the first connection
    ap.advance(6.0)
    ap.drain_texts()  # the estimator's
    assert ap.mode == Mode.INITIALISING and not ap.initialised
    assert ap.set_mode(Mode.GUIDED, 6.0) == Result.ACCEPTED and ap.mode == Mode.GUIDED
    assert ap.arm(6.0) == Result.FAILED
    assert [t.text for t in ap.drain_texts()] == ["Arm: System not initialised"]
    ap.advance(7.4)
    assert ap.mode == Mode.MANUAL and ap.initialised
    assert [t.text for t in ap.drain_texts()] == ["ArduPilot Ready"]
    assert ap.arm(7.4) == Result.ACCEPTED and ap.mode == Mode.MANUAL
    assert not ap.set_position_target(7.5, Frame.BODY_NED, VELOCITY_AND_YAW_RATE_MASK, 1.0, 0.0, 0.0, 0.0)
    assert RoverSettings().init_s == 0.0, "the pure model's default; `[sitl] init_s` is ArduRover's"


def test_a_velocity_target_acts_after_the_dead_time() -> None:
    """ArduRover's controllers answer a velocity target about 0.1 s after it arrives (docs/ardurover.md):
    with `dead_time_s` the rover drives the target it had until then, and stops as late."""
    late = guided_armed(RoverSettings(**{**SETTINGS.__dict__, "dead_time_s": 0.1}))
    drive(late, 1.0, 0.0, 0.0, 0.1, period_s=0.01)
    assert late.pose_enu[0] == pytest.approx(0.0, abs=1e-9), "nothing yet in the first 0.1 s"
    drive(late, 1.0, 0.0, 0.1, 1.1, period_s=0.01)
    assert late.pose_enu[0] == pytest.approx(1.0, abs=0.02), "then as commanded, 0.1 s behind"
    drive(late, 0.0, 0.0, 1.1, 1.15, period_s=0.01)
    assert late.speed_mps == pytest.approx(1.0), "a stop, too, acts 0.1 s later"
    drive(late, 0.0, 0.0, 1.15, 1.3, period_s=0.01)
    assert late.speed_mps == pytest.approx(0.0)
    late.disarm(1.3)
    assert late.target is None, "disarming forgets targets still on their way"


def test_a_turn_rate_of_its_own_and_a_slip_to_the_left_as_ardurover_skid_steers() -> None:
    """ArduRover's rover-skid turns within 0.05 s where its speed takes 0.22 s, and moves 1.5° left of its
    heading plus 2.5° per rad/s of turn (docs/ardurover.md); `fleet sitl` does so when told."""
    settings = RoverSettings(
        **{**SETTINGS.__dict__, "time_constant_s": 0.22, "turn_time_constant_s": 0.05}
        | {"slip_rad": math.radians(1.5), "slip_rad_per_radps": math.radians(2.5)}
    )
    ap = guided_armed(settings)
    drive(ap, 1.0, -0.4, 0.0, 0.15, period_s=0.01)  # ω = 0.4 left: NED yaw rate −0.4
    assert ap.omega_radps == pytest.approx(0.4 * (1.0 - math.exp(-3.0)), abs=0.01), "three turn lags in 0.15 s"
    assert ap.speed_mps == pytest.approx(1.0 - math.exp(-0.15 / 0.22), abs=0.02)
    straight = guided_armed(settings)
    drive(straight, 1.0, 0.0, 0.0, 5.0)
    x, y, theta = straight.pose_enu
    assert theta == pytest.approx(0.0) and y / x == pytest.approx(math.tan(math.radians(1.5)), rel=0.02)
    assert straight.slip_rad == pytest.approx(math.radians(1.5))
