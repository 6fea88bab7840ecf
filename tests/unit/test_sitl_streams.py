"""The SITL rover's pure helpers: telemetry rates, faults, flat-earth geodesy, parameters."""

from __future__ import annotations

import pytest

from sim.faults import DelayLine, Faults, FaultSettings
from sim.geo import latlon_to_offset, offset_to_latlon
from sim.rover_params import INT8, REAL32, rover_params
from sim.streams import MessageSchedule

POS, ATT, OFF = 32, 30, 24


def count(schedule: MessageSchedule, msg_id: int, start_s: float, end_s: float, tick_s: float = 0.001) -> int:
    n, t = 0, start_s
    while t < end_s:
        n += schedule.due(t).count(msg_id)
        t += tick_s
    return n


def test_default_rates_and_interval_changes() -> None:
    schedule = MessageSchedule({POS: 1.0, ATT: 1.0, OFF: None}, now_s=0.0)
    assert count(schedule, POS, 0.0, 10.0) == 10
    assert schedule.set_interval(POS, 50_000, 10.0)  # 20 Hz
    assert count(schedule, POS, 10.0, 20.0) == pytest.approx(200, abs=1)
    assert schedule.set_interval(POS, -1, 20.0)  # off
    assert count(schedule, POS, 20.0, 22.0) == 0
    assert schedule.interval_s(POS) is None
    assert schedule.set_interval(POS, 0, 22.0)  # default again
    assert schedule.interval_s(POS) == 1.0
    assert schedule.set_interval(OFF, 100_000, 22.0)  # a message off by default can be asked for
    assert count(schedule, OFF, 22.0, 23.0) == pytest.approx(10, abs=1)


def test_unknown_messages_and_bad_intervals_are_refused() -> None:
    schedule = MessageSchedule({POS: 1.0}, now_s=0.0)
    assert not schedule.set_interval(999, 1000, 0.0)
    assert not schedule.set_interval(POS, -2, 0.0)


def test_a_stall_does_not_cause_a_burst() -> None:
    schedule = MessageSchedule({POS: 0.1}, now_s=0.0)
    schedule.due(0.0)
    assert schedule.due(5.0) == [POS]
    assert schedule.due(5.01) == []


def test_rates_are_clamped() -> None:
    schedule = MessageSchedule({POS: 1.0}, now_s=0.0)
    schedule.set_interval(POS, 1, 0.0)
    assert schedule.interval_s(POS) == pytest.approx(0.0025)


def test_faults_are_seeded_and_roughly_the_asked_fraction() -> None:
    a = Faults(FaultSettings(position_noise_m=0.5, packet_loss=0.3), seed=7, robot_number=2)
    b = Faults(FaultSettings(position_noise_m=0.5, packet_loss=0.3), seed=7, robot_number=2)
    drops_a = [a.lose_outgoing() for _ in range(2000)]
    assert drops_a == [b.lose_outgoing() for _ in range(2000)]
    assert 0.25 < sum(drops_a) / 2000 < 0.35
    noise = [a.position_noise_m()[0] for _ in range(2000)]
    assert 0.45 < (sum(x * x for x in noise) / len(noise)) ** 0.5 < 0.55
    clean = Faults(FaultSettings(), seed=0, robot_number=0)
    assert not any(clean.lose_incoming() for _ in range(100)) and clean.position_noise_m() == (0.0, 0.0)


def test_delay_line() -> None:
    line: DelayLine[str] = DelayLine(0.2)
    line.put("a", 1.0)
    line.put("b", 1.1)
    assert line.ready(1.15) == [] and line.next_release_s() == pytest.approx(1.2)
    assert line.ready(1.25) == ["a"]
    assert line.ready(2.0) == ["b"] and line.next_release_s() is None


def test_flat_earth_round_trip_and_scale() -> None:
    datum = (-35.363261, 149.165230)
    lat, lon = offset_to_latlon(datum, 100.0, -50.0)
    assert lat > datum[0] and lon < datum[1]
    assert (lat - datum[0]) * 111319.49 == pytest.approx(100.0, rel=1e-4)
    assert latlon_to_offset(datum, lat, lon) == pytest.approx((100.0, -50.0))


def test_params() -> None:
    params = rover_params(3, 2.0, 1.0, 2.0)
    found = params.find("WP_SPEED")
    assert found is not None and found[1].value == 2.0 and found[1].type == REAL32
    assert params.find("MAV_SYSID")[1].value == 3  # type: ignore[index]
    assert params.find("SYSID_THISMAV") is None, "4.7 names, as AUTOPILOT_VERSION reports 4.7"
    index, param = params.set("INITIAL_MODE", 4.4)  # type: ignore[misc]
    assert param.value == 4.0 and param.type == INT8 and params.at(index) == param
    assert params.set("NO_SUCH_PARAM", 1.0) is None
    assert params.set("WP_SPEED", float("nan")) is None
