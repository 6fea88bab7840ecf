"""The SITL rover's start-up gates, position guidance, MAVFTP answers and shared signing state,
on virtual time and without sockets."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim import ekf, ftp
from sim.autopilot import (
    VELOCITY_AND_YAW_RATE_MASK,
    Frame,
    Mode,
    Result,
    RoverAutopilot,
    RoverSettings,
)
from sim.endpoint import _VehicleMavlink
from sim.guidance import PositionTarget, steer_to
from sim.signing_state import SigningState

FAST = RoverSettings(max_accel_mps2=2.0, time_constant_s=0.05, physics_hz=100.0, ekf_ready_s=0.0)
POSITION_ONLY = 0x0DF8  # what MAVProxy's `position` sends
POSITION_AND_VELOCITY = 0x0DC0


def run(ap: RoverAutopilot, start_s: float, end_s: float, step_s: float = 0.05) -> None:
    t = start_s
    while t < end_s:
        t += step_s
        ap.advance(t)


def texts(ap: RoverAutopilot) -> list[str]:
    return [t.text for t in ap.drain_texts()]


def test_arming_and_guided_wait_for_the_ekf_with_ardupilots_texts() -> None:
    ap = RoverAutopilot((0.0, 0.0, 0.0), RoverSettings(ekf_ready_s=40.0), now_s=0.0)
    assert RoverSettings().ekf_ready_s == ekf.DEFAULT_READY_S == 40.0, "the default is ArduRover's start-up"
    assert ap.ekf.flags(0.5) == ekf.UNINITIALIZED and ap.ekf.flags(5.0) == ekf.ALIGNING_FLAGS
    assert ap.arm(10.0) == Result.FAILED and texts(ap) == [ekf.ARM_REFUSED_TEXT]
    assert ap.set_mode(Mode.GUIDED, 10.0) == Result.FAILED and texts(ap) == ["Flight mode change failed"]
    assert ap.set_mode(Mode.HOLD, 10.0) == Result.ACCEPTED, "modes without a position are allowed"
    run(ap, 10.0, 39.5, step_s=0.5)
    assert texts(ap) == [ekf.PREARM_TEXT], "the failing pre-arm check is repeated every 30 s"
    run(ap, 39.5, 40.1)
    assert texts(ap) == list(ekf.READY_TEXTS) and "EKF3 IMU0 is using GPS" in ekf.READY_TEXTS
    assert ap.ekf.flags(40.1) == ekf.READY_FLAGS == 0x33F
    assert ap.set_mode(Mode.GUIDED, 40.2) == Result.ACCEPTED and ap.arm(40.2) == Result.ACCEPTED
    run(ap, 40.2, 100.0, step_s=1.0)
    assert "EKF3 IMU0 is using GPS" not in texts(ap), "announced once"


def test_prearm_delay_still_refuses_after_the_ekf_is_ready() -> None:
    ap = RoverAutopilot((0.0, 0.0, 0.0), RoverSettings(ekf_ready_s=1.0, prearm_delay_s=5.0), now_s=0.0)
    assert ap.arm(2.0) == Result.FAILED and texts(ap)[-1].startswith("PreArm: ")
    assert ap.arm(5.5) == Result.ACCEPTED


def test_steering_stops_within_the_radius_and_pivots_first() -> None:
    target = PositionTarget(10.0, 0.0)
    far = steer_to((0.0, 0.0, 0.0), target, 2.0, 2.0, 1.0, 2.0)
    assert far.speed_mps == pytest.approx(2.0) and far.omega_radps == 0.0 and not far.reached
    behind = steer_to((0.0, 0.0, math.pi), target, 2.0, 2.0, 1.0, 2.0)
    assert behind.speed_mps == 0.0 and abs(behind.omega_radps) == 2.0, "a skid-steered rover turns on the spot"
    near = steer_to((8.5, 0.0, 0.0), target, 2.0, 2.0, 1.0, 2.0)
    assert near.reached and near.speed_mps == 0.0 and near.distance_m == pytest.approx(1.5)


@pytest.mark.parametrize(
    ("frame", "north_m", "east_m", "expected_enu"),
    [
        (Frame.LOCAL_NED, 5.0, 10.0, (10.0, 5.0)),  # from the origin
        (Frame.LOCAL_OFFSET_NED, 5.0, 10.0, (11.0, 7.0)),  # from the vehicle at (1, 2)
        (Frame.BODY_NED, 10.0, 0.0, (1.0, 12.0)),  # 10 m ahead of a rover heading north
    ],
)
def test_position_targets_drive_there_and_stop(
    frame: Frame, north_m: float, east_m: float, expected_enu: tuple[float, float]
) -> None:
    ap = RoverAutopilot((1.0, 2.0, math.pi / 2.0), FAST, now_s=0.0)
    assert ap.set_mode(Mode.GUIDED, 0.0) == Result.ACCEPTED and ap.arm(0.0) == Result.ACCEPTED
    assert ap.set_position_target(0.0, frame, POSITION_ONLY, 0.0, 0.0, 0.0, 0.0, north_m, east_m)
    assert ap.goal is not None and (ap.goal.x_m, ap.goal.y_m) == pytest.approx(expected_enu)
    run(ap, 0.0, 40.0)  # no target timeout for positions
    x_m, y_m, _ = ap.pose_enu
    distance = math.hypot(x_m - expected_enu[0], y_m - expected_enu[1])
    assert distance <= FAST.wp_radius_m + 0.3 and abs(ap.speed_mps) < 0.01
    assert ap.steering is not None and ap.steering.reached


def test_position_with_velocity_caps_the_speed_and_velocity_path_is_unchanged() -> None:
    ap = RoverAutopilot((0.0, 0.0, 0.0), FAST, now_s=0.0)
    ap.set_mode(Mode.GUIDED, 0.0)
    ap.arm(0.0)
    assert ap.set_position_target(0.0, Frame.LOCAL_NED, POSITION_AND_VELOCITY, 0.5, 0.0, 0.0, 0.0, 0.0, 20.0)
    run(ap, 0.0, 5.0)
    assert ap.speed_mps == pytest.approx(0.5, abs=0.02)
    # a velocity target replaces the position target and keeps its 3 s timeout
    assert ap.set_position_target(5.0, Frame.BODY_NED, VELOCITY_AND_YAW_RATE_MASK, 1.0, 0.0, 0.0, 0.0)
    assert ap.goal is None and ap.target is not None
    run(ap, 5.0, 9.0)
    assert ap.target is None and "target not received last 3secs, stopping" in texts(ap)
    # accelerations, or a yaw with a position, are not consumed
    assert not ap.set_position_target(9.0, Frame.LOCAL_NED, 0x0C38, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0)
    assert not ap.set_position_target(9.0, Frame.LOCAL_NED, 0x09F8, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0)


def test_a_goal_needs_guided_and_waits_for_arming() -> None:
    ap = RoverAutopilot((0.0, 0.0, 0.0), FAST, now_s=0.0)
    assert not ap.set_goal(0.0, 5.0, 0.0), "outside GUIDED a fly-to is refused"
    ap.set_mode(Mode.GUIDED, 0.0)
    assert ap.set_goal(0.0, 5.0, 0.0)
    run(ap, 0.0, 2.0)
    assert ap.pose_enu[0] == 0.0, "disarmed: it does not move"
    ap.arm(2.0)
    run(ap, 2.0, 15.0)
    assert 3.0 - 0.3 <= ap.pose_enu[0] <= 5.0


def test_ftp_is_answered_at_once_with_a_nak() -> None:
    request = ftp.HEADER.pack(7, 0, ftp.OPEN_FILE_RO, 14, 0, 0, 0, 0) + b"@PARAM/param.pck"
    answer = bytes(ftp.reply(list(request)) or [])
    assert len(answer) == ftp.PAYLOAD_LEN
    seq, session, opcode, size, req_opcode, _, _, _ = ftp.HEADER.unpack_from(answer)
    assert (seq, session, opcode, size, req_opcode) == (8, 0, ftp.NAK, 1, ftp.OPEN_FILE_RO)
    assert answer[ftp.HEADER.size] == ftp.ERR_FILE_NOT_FOUND
    terminate = bytes(ftp.reply(list(ftp.HEADER.pack(9, 0, ftp.TERMINATE_SESSION, 0, 0, 0, 0, 0))) or [])
    assert terminate[3] == ftp.ACK  # after seq (2 bytes) and session
    assert ftp.reply([1, 2, 3]) is None and ftp.reply(list(ftp.HEADER.pack(1, 0, ftp.NAK, 0, 0, 0, 0, 0))) is None


class _Sink:
    def __init__(self) -> None:
        self.data = bytearray()

    def write(self, data: bytes) -> None:
        self.data += data


def _signed_frames(key: bytes, count: int) -> list[bytes]:
    sink = _Sink()
    sender = mavlink.MAVLink(sink, srcSystem=255, srcComponent=190)
    sender.signing.secret_key, sender.signing.sign_outgoing, sender.signing.link_id = key, True, 0
    sender.signing.timestamp = 1_000_000_000
    frames = []
    for _ in range(count):
        sink.data.clear()
        sender.heartbeat_send(6, 8, 0, 0, 0)
        frames.append(bytes(sink.data))
    return frames


def _decoder(state: SigningState, key: bytes) -> _VehicleMavlink:
    codec = _VehicleMavlink(_Sink(), srcSystem=1, srcComponent=1)
    codec.state = state
    codec.robust_parsing = True
    codec.signing.secret_key = key
    return codec


def _accepted(codec: _VehicleMavlink, frame: bytes) -> bool:
    return any(m.get_type() == "HEARTBEAT" for m in codec.parse_buffer(frame) or [])


def test_a_signed_frame_is_refused_on_any_connection_once_seen_and_after_a_restart(tmp_path: Path) -> None:
    key = bytes(range(32))
    first, second = _signed_frames(key, 2)
    state = SigningState(tmp_path / "state.json")
    link_a, link_b = _decoder(state, key), _decoder(state, key)
    assert _accepted(link_a, first)
    assert not _accepted(link_b, first), "replayed on another connection"
    assert not _accepted(link_a, first), "replayed on the same connection"
    state.save(0.0, force=True)
    restarted = SigningState(tmp_path / "state.json")
    assert not _accepted(_decoder(restarted, key), first), "replayed after a restart"
    assert _accepted(_decoder(restarted, key), second), "a newer frame still passes"


def test_a_bad_signature_does_not_advance_the_stream(tmp_path: Path) -> None:
    key = bytes(range(32))
    (good,) = _signed_frames(key, 1)
    forged = _signed_frames(bytes(32 * [7]), 1)[0]  # the same timestamp, the wrong key
    state = SigningState(None)
    codec = _decoder(state, key)
    assert not _accepted(codec, forged) and state.streams == {}
    assert _accepted(codec, good)
