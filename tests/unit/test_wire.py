import math

import msgpack
import pytest

from fleet.contract.keys import Keys
from fleet.contract.wire import FormationMsg, Liveliness, Pose, Trace, WireError, decode, encode
from fleet.core.hierarchy import Label

NOW = 1_800_000_000.0


def test_pose_round_trip_is_a_plain_msgpack_map() -> None:
    pose = Pose(t=NOW, x=1.0, y=-2.0, theta=0.5, v=1.0, omega=0.1)
    raw = encode(pose)
    assert msgpack.unpackb(raw) == {"t": NOW, "x": 1.0, "y": -2.0, "theta": 0.5, "v": 1.0, "omega": 0.1}
    assert decode(Pose, raw) == pose


def test_integers_are_numbers_and_extra_fields_are_ignored() -> None:
    raw = msgpack.packb({"t": int(NOW), "x": 1, "y": 2, "theta": 0, "v": 0, "omega": 0, "frame": "enu"})
    assert decode(Pose, raw).x == 1.0


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xc1garbage",
        msgpack.packb([1, 2, 3]),
        msgpack.packb({"t": NOW, "x": 1.0}),
        msgpack.packb({"t": NOW, "x": "1", "y": 0.0, "theta": 0.0, "v": 0.0, "omega": 0.0}),
        msgpack.packb({"t": NOW, "x": True, "y": 0.0, "theta": 0.0, "v": 0.0, "omega": 0.0}),
        msgpack.packb({"t": NOW, "x": math.nan, "y": 0.0, "theta": 0.0, "v": 0.0, "omega": 0.0}),
        msgpack.packb({"t": NOW, "x": math.inf, "y": 0.0, "theta": 0.0, "v": 0.0, "omega": 0.0}),
        msgpack.packb({"t": NOW, "x": 1e12, "y": 0.0, "theta": 0.0, "v": 0.0, "omega": 0.0}),
        msgpack.packb({"t": 12.0, "x": 0.0, "y": 0.0, "theta": 0.0, "v": 0.0, "omega": 0.0}),
    ],
)
def test_malformed_poses_are_refused(payload: bytes) -> None:
    with pytest.raises(WireError):
        decode(Pose, payload)


def test_formation_commands_need_a_positive_stretch() -> None:
    good = {"phi": 0.0, "alpha": 1.0, "beta": 1.0, "gamma": 0.0, "start": NOW, "duration": 2.0}
    assert decode(FormationMsg, msgpack.packb(good)).duration == 2.0
    with pytest.raises(WireError, match="alpha"):
        decode(FormationMsg, msgpack.packb({**good, "alpha": -1.0}))


def test_keys_follow_the_contract() -> None:
    keys = Keys("example1")
    assert keys.pose(Label(2, 1, 3)) == "fleet/example1/pose/2/1/3"
    assert keys.alive(Label(0, 0, 0)) == "fleet/example1/alive/0/0/0"
    assert keys.formation(2) == "fleet/example1/formation/2"
    assert keys.label_of("fleet/example1/pose/2/1/3") == Label(2, 1, 3)


TRACE = {"t": NOW, "cmd": NOW + 0.001, "src": 1, "src_t": NOW - 0.02, "src_rx": NOW - 0.01}


@pytest.mark.parametrize("field", ["t", "cmd", "src_t", "src_rx"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_traces_refuse_nan_and_infinity(field: str, value: float) -> None:
    assert decode(Trace, msgpack.packb(TRACE)).src == 1
    with pytest.raises(WireError, match=field):
        decode(Trace, msgpack.packb({**TRACE, field: value}))


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_recorded_liveliness_refuses_nan_and_infinity(value: float) -> None:
    assert decode(Liveliness, msgpack.packb({"t": NOW, "alive": True})).alive
    with pytest.raises(WireError, match="t"):
        decode(Liveliness, msgpack.packb({"t": value, "alive": False}))
