"""The per-period fast paths give exactly what the general ones give: the bytes of `encode(Model(...))`
and its refusals (`encode_fields`), the values and refusals of `decode(Reference, ...)`
(`decode_reference`), a SimBridge's float vehicle the batched `step`, a follower's published
reference the one `reference_message` builds from its arrays."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from bridges.sim import SimBridge
from fleet.contract.wire import (
    FAST_FIELDS,
    MAX_SPEED_MPS,
    Pose,
    Reference,
    ReferenceValues,
    WireError,
    decode,
    decode_reference,
    encode,
    encode_fields,
    reference_message,
)
from fleet.core.formation import Heading
from fleet.core.unicycle import VehicleLimits, VehicleState, step
from fleet.core.virtual_leader import Kinematics, UnicyclePose
from fleet.runtime.references import Chosen

NAMES = {model: [name for name, _ in fields] for model, fields in FAST_FIELDS.items()}
finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False)


@given(st.floats(min_value=1e9, max_value=4e9), st.lists(finite, min_size=12, max_size=12))
def test_encode_fields_packs_the_bytes_the_model_does(t_s: float, values: list[float]) -> None:
    for model in (Pose, Reference):
        row = (t_s, *values[: len(NAMES[model]) - 1])
        assert encode_fields(model, row) == encode(model(**dict(zip(NAMES[model], row, strict=True))))


@given(st.floats(min_value=1e9, max_value=4e9), st.lists(finite, min_size=12, max_size=12))
def test_decode_reference_reads_what_decode_reads(t_s: float, values: list[float]) -> None:
    payload = encode_fields(Reference, (t_s, *values))
    fast = decode_reference(payload)
    assert isinstance(fast, ReferenceValues), "encode_fields' own layout takes the fast path"
    assert fast._asdict() == decode(Reference, payload).model_dump()


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, MAX_SPEED_MPS * 1.01])
@pytest.mark.parametrize("field", ["t", "x", "vy", "leader_domega"])
def test_decode_reference_refuses_what_decode_refuses(bad: float, field: str) -> None:
    good = {name: 0.0 for name in NAMES[Reference]} | {"t": 1.7e9}
    payload = msgpack.packb(good | {field: bad}, use_bin_type=True)
    try:
        expected = decode(Reference, payload).model_dump()  # within this field's bounds (a speed bound for x)
    except WireError as general:
        with pytest.raises(WireError) as fast:
            decode_reference(payload)
        assert str(fast.value) == str(general)
        return
    assert decode_reference(payload)._asdict() == expected  # type: ignore[union-attr]


OLDER_SENDER = {name: 0.0 for name in NAMES[Reference][:10]} | {"t": 1.7e9}  # no leader_* fields


@pytest.mark.parametrize(
    "payload",
    [
        msgpack.packb(OLDER_SENDER | {"x": 1, "y": 2}),
        msgpack.packb(dict(reversed(list(OLDER_SENDER.items())))),
        b"\xc1 not msgpack at all",
        encode_fields(Reference, (1.7e9, *[0.0] * 12))[:-1],
    ],
    ids=["ints", "another key order, fields left out", "garbage", "cut short"],
)
def test_decode_reference_hands_any_other_layout_to_decode(payload: bytes) -> None:
    try:
        expected: object = decode(Reference, payload).model_dump()
    except WireError as error:
        with pytest.raises(WireError, match=str(error)):
            decode_reference(payload)
        return
    got = decode_reference(payload)
    assert isinstance(got, Reference) and got.model_dump() == expected


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, MAX_SPEED_MPS * 1.01, 1])
def test_encode_fields_refuses_what_the_model_refuses(bad: float) -> None:
    row = (1.7e9, 1.0, 2.0, 0.5, bad, 0.1)  # v: a speed
    if isinstance(bad, int):  # strict: an int where a float belongs is the model's call, taken as it takes it
        assert encode_fields(Pose, row) == encode(Pose(**dict(zip(NAMES[Pose], row, strict=True))))
        return
    with pytest.raises(ValidationError):
        encode_fields(Pose, row)
    with pytest.raises(ValidationError):
        encode_fields(Pose, (1.0, 1.0, 2.0, 0.5, 1.0, 0.1))  # a time before 2000


def test_a_follower_publishes_the_reference_its_arrays_give() -> None:
    floats = (1.0, 2.0, 0.3, -0.4, 0.01, 0.02, 0.7, 0.5, 0.05)
    point = Kinematics(np.array(floats[0:2]), np.array(floats[2:4]), np.array(floats[4:6]))
    pose = UnicyclePose(*(np.array(v) for v in (floats[0], floats[1], *floats[6:])))
    heading = Heading(0.2, 0.01, 0.0)
    with_floats = Chosen(point, pose, heading, 0, 0.0, floats=floats)
    chosen = Chosen(point, pose, heading, 0)
    expected = encode(reference_message(1.7e9, point, pose, heading))
    assert encode_fields(Reference, with_floats.reference_values(1.7e9)) == expected
    assert encode_fields(Reference, chosen.reference_values(1.7e9)) == expected


@given(st.lists(st.tuples(finite, finite, st.floats(min_value=0.0, max_value=0.2)), min_size=1, max_size=20))
def test_a_sim_bridge_moves_as_the_batched_step(commands: list[tuple[float, float, float]]) -> None:
    limits = VehicleLimits(max_speed_mps=2.0, max_omega_radps=1.5)
    now = [1.7e9]
    bridge = SimBridge((1.0, -2.0, 0.3), limits, lambda: now[0])
    bridge.start()
    state = VehicleState.at(np.array([1.0, 1.0]), np.array([-2.0, -2.0]), np.array([0.3, 0.3]))  # numpy's path
    for v, omega, dt in commands:
        bridge.send(v, omega)
        before = now[0]
        now[0] += dt
        step(state, np.array([v, v]), np.array([omega, omega]), now[0] - before, limits)  # the bridge's own dt
        pose = bridge.latest_pose()
        expected = (state.x_m[0], state.y_m[0], state.theta_rad[0], state.v_mps[0], state.omega_radps[0])
        assert (pose.x_m, pose.y_m, pose.theta_rad, pose.v_mps, pose.omega_radps) == pytest.approx(expected, abs=1e-9)


def test_fleet_time_read_without_an_estimate_is_the_estimates_reading() -> None:
    from memory_zenoh import MemoryZenoh

    from fleet.contract.keys import Keys
    from fleet.core.clock_sync import Exchange
    from fleet.runtime.fleet_time import ESTIMATE_REUSE_S, FleetTime, TimeClient

    mono = [50.0]
    client = TimeClient(MemoryZenoh().session(), Keys("hot"), monotonic=lambda: mono[0])
    clock = FleetTime(0.1, wall=lambda: 2e9, monotonic=lambda: mono[0], source=client)
    assert client.fleet_time_at(mono[0]) is None and clock() == 2e9, "the wall clock until fleet time is known"
    client.sync.add(Exchange(49.99, 1.7e9 + 49.995, 1.7e9 + 49.996, 50.0, "router", 0.001))
    for dt in (0.0, 0.02, 0.5, ESTIMATE_REUSE_S * 0.99, ESTIMATE_REUSE_S * 1.5):
        mono[0] = 50.0 + dt
        estimate = client.estimate(mono[0])
        assert estimate is not None
        assert clock() == client.fleet_time_at(mono[0]) == estimate.fleet_time_s(mono[0])


def test_known_now_makes_the_checks_decision_on_the_estimate_alone() -> None:
    """An agent's period reads `known_now` (no wall clock), the whole `check` only for its status: the two
    agree on whether fleet time may be driven on, and on the time, as the carried bound widens with silence."""
    from memory_zenoh import MemoryZenoh

    from fleet.contract.keys import Keys
    from fleet.core.clock_sync import Exchange
    from fleet.runtime.fleet_time import ESTIMATE_REUSE_S, FleetTime, TimeClient

    mono = [50.0]
    client = TimeClient(MemoryZenoh().session(), Keys("hot"), monotonic=lambda: mono[0])
    clock = FleetTime(0.0023, wall=lambda: 2e9, monotonic=lambda: mono[0], source=client)  # 1.75 ms, +0.4 ms a s
    assert clock.known_now() is None and not clock.check().ok, "unknown before any answer"
    assert FleetTime(0.1, wall=lambda: 2e9).known_now() is None, "no source: the check decides"
    client.sync.add(Exchange(49.998, 1.7e9 + 49.999, 1.7e9 + 49.9995, 50.0, "router", 0.001))
    assert clock.known_now() is None, "an estimate not built yet: the check builds it"
    decisions = []
    for dt in (0.0, 0.5, 1.0, 2.0, ESTIMATE_REUSE_S * 0.99, ESTIMATE_REUSE_S * 1.5):
        mono[0] = 50.0 + dt
        check, known = clock.check(), clock.known_now()
        assert (known is not None) == check.ok, f"{dt} s after the answer"
        if known is not None:
            assert known == client.fleet_time_at(mono[0]) and check.fleet_time_s in (None, known)
        decisions.append(check.ok)
    assert decisions == [True, True, True, False, False, False], "the bound crossed as it widened, both saw it"
