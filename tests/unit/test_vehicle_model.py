"""A vehicle that answers late (fleet.core.vehicle_model): the predictor and the lag's inverse on their own,
then a follower's agent through a formation change on `fleet sitl`'s rover told ArduRover's response
(docs/ardurover.md: 0.1 s dead time, speed 0.22 s and turn rate 0.05 s behind, a slip as it turns), with
`[bridge] lead_s`, `speed_lag_s`, `turn_lag_s` and `steer_by` off and on."""

from __future__ import annotations

import math

import numpy as np
import pytest
from memory_bridge import MemoryBridge, VirtualClock
from memory_zenoh import MemoryZenoh

from fleet.config import FleetConfig, parse_config
from fleet.contract.bridge import MeasuredPose
from fleet.contract.keys import Keys
from fleet.contract.wire import FormationMsg, Mission, encode, reference_message
from fleet.core.formation import Formation, Heading
from fleet.core.hierarchy import LEADER, Label
from fleet.core.vehicle_model import VehicleModel, lag_inverse_one, predict_one
from fleet.runtime.agent import Agent
from fleet.runtime.commands import to_command
from sim.autopilot import VELOCITY_AND_YAW_RATE_MASK, Frame, Mode, Result, RoverAutopilot, RoverSettings

ARDUROVER = VehicleModel(dead_time_s=0.1, speed_lag_s=0.22, turn_lag_s=0.05)
FOLLOWER = Label(1, 0, 1)
CHANGE_AT_S, CHANGE_S = 10.0, 4.0


def test_the_prediction_counts_the_commands_on_their_way_and_the_lags() -> None:
    dead = VehicleModel(dead_time_s=0.2)
    # at rest, told 1 m/s 0.1 s ago: it starts in 0.1 s and covers 0.1 m by 0.2 s from now
    x, y, theta = predict_one((0.0, 0.0, 0.0, 0.0, 0.0), 0.0, 0.2, [(-0.1, 1.0, 0.0)], dead)
    assert (x, y, theta) == pytest.approx((0.1, 0.0, 0.0), abs=1e-9)
    # nothing sent that it knows of: its measured speeds carry on
    x, y, _ = predict_one((0.0, 0.0, 0.0, 0.5, 0.0), 0.0, 0.2, [], dead)
    assert x == pytest.approx(0.1)
    # a speed lag: from rest to 1 m/s at once, covers t − τ(1 − e^(−t/τ))
    lag = VehicleModel(speed_lag_s=0.25)
    x, _, _ = predict_one((0.0, 0.0, 0.0, 0.0, 0.0), 0.0, 0.5, [(0.0, 1.0, 0.0)], lag)
    assert x == pytest.approx(0.5 - 0.25 * (1.0 - math.exp(-2.0)), abs=2e-3)
    ideal = VehicleModel()
    assert predict_one((1.0, 2.0, 0.3, 1.0, 0.0), 0.0, 0.0, [(0.0, 2.0, 1.0)], ideal) == (1.0, 2.0, 0.3)


def test_the_lag_inverse_makes_a_first_order_lag_put_out_the_law() -> None:
    model, period_s = VehicleModel(speed_lag_s=0.2, turn_lag_s=0.05), 0.05
    v = omega = 0.0
    law = [(0.5 + 0.3 * math.sin(0.5 * k * period_s), 0.2 * math.cos(0.7 * k * period_s)) for k in range(200)]
    worst = 0.0
    for k in range(1, len(law)):
        command = lag_inverse_one(law[k], law[k - 1], period_s, model, (10.0, 10.0))
        for _ in range(50):  # the lag, integrated finely, under the command held over the period
            v += (command[0] - v) * (1.0 - math.exp(-period_s / 50 / model.speed_lag_s))
            omega += (command[1] - omega) * (1.0 - math.exp(-period_s / 50 / model.turn_lag_s))
        if k > 40:
            worst = max(worst, abs(v - law[k][0]), abs(omega - law[k][1]))
    assert worst < 0.01, f"the lagged vehicle puts out the law within {worst:.4f}"
    assert lag_inverse_one((1.0, 1.0), (0.0, 0.0), period_s, model, (0.5, 0.5)) == (1.5, 1.5), "bounded"
    assert lag_inverse_one((1.0, 1.0), (0.0, 0.0), period_s, VehicleModel(), (0.5, 0.5)) == (1.0, 1.0)


class SitlVehicle(MemoryBridge):
    """`fleet sitl`'s rover (sim.autopilot, armed in GUIDED) told ArduRover's response: each (v, ω) sent is its
    velocity target, as the MAVLink bridge would send it; its pose and speeds are what it would report."""

    def __init__(self, clock: VirtualClock, pose: MeasuredPose, slip_deg: tuple[float, float] = (0.0, 0.0)) -> None:
        super().__init__(pose)
        settings = RoverSettings(
            max_accel_mps2=10.0,
            time_constant_s=ARDUROVER.speed_lag_s,
            turn_time_constant_s=ARDUROVER.turn_lag_s,
            dead_time_s=ARDUROVER.dead_time_s,
            slip_rad=math.radians(slip_deg[0]),
            slip_rad_per_radps=math.radians(slip_deg[1]),
            ekf_ready_s=0.0,
            physics_hz=200.0,
        )
        self.clock = clock
        self.rover = RoverAutopilot((pose.x_m, pose.y_m, pose.theta_rad), settings, now_s=clock())
        self.rover.vehicle.v_mps[0] = pose.v_mps  # under way, as on the circle
        assert (
            self.rover.set_mode(Mode.GUIDED, clock()) == Result.ACCEPTED and self.rover.arm(clock()) == Result.ACCEPTED
        )

    def send(self, v_mps: float, omega_radps: float) -> None:
        super().send(v_mps, omega_radps)
        self.rover.set_position_target(
            self.clock(), Frame.BODY_NED, VELOCITY_AND_YAW_RATE_MASK, v_mps, 0.0, 0.0, -omega_radps
        )

    def move_to(self, t_s: float) -> None:
        rover = self.rover
        rover.advance(t_s)
        x, y, theta = rover.pose_enu
        self.pose = MeasuredPose(t_s, x, y, theta, rover.speed_mps, rover.omega_radps, theta + rover.slip_rad)


def pair(compensated: bool, steer_by: str = "heading") -> FleetConfig:
    model = f"lead_s = {ARDUROVER.dead_time_s}\nspeed_lag_s = {ARDUROVER.speed_lag_s}\n"
    model += f'turn_lag_s = {ARDUROVER.turn_lag_s}\nsteer_by = "{steer_by}"\n'
    return parse_config(
        f"""
[fleet]
name = "late"
rate_hz = 20.0

[leader]
path = "circle"
speed_mps = 0.8
radius_m = 15.0

[[levels]]
children = 1
offsets = [[0.0, 2.0]]  # through the change it speeds up to 1.5 m/s and slows again, within its limits

[bridge]
kind = "sim"
{model if compensated else ""}
"""
    )


def follower_error_m(
    compensated: bool, steer_by: str = "heading", slip: tuple[float, float] = (0.0, 0.0)
) -> np.ndarray:
    """The follower's distance from its slot every period from the change's start to 8 s after its end."""
    config = pair(compensated, steer_by)
    clock, network = VirtualClock(), MemoryZenoh()
    t0 = clock()
    formation = Formation(config.level_specs())
    change = FormationMsg(phi=0.6, alpha=1.0, beta=1.5, gamma=0.0, start=t0 + CHANGE_AT_S, duration=CHANGE_S)
    formation.timeline(1).add(to_command(change))
    path, number = config.leader.build(), config.hierarchy.by_label(FOLLOWER).number

    def slots(t_s: float):  # type: ignore[no-untyped-def]
        leader = path.at(t_s - t0)
        points, targets = formation.virtual_leaders(leader, t_s, np.zeros((2, 2)))
        return points, targets, Heading(leader.theta_rad, leader.omega_radps, leader.domega_radps2)

    points, targets, _ = slots(t0)
    start = MeasuredPose(t0, *(float(v) for v in points.position_m[number]), float(targets.theta_rad[number]), 0.8, 0.0)
    vehicle = SitlVehicle(clock, start, slip)
    agent = Agent(config, FOLLOWER, network.session(), vehicle, clock, clock, alone=True)
    agent.declare()
    fleet, keys = network.session(), Keys(config.fleet.name)
    fleet.put(keys.mission, encode(Mission(t0=t0)))
    fleet.put(keys.formation(1), encode(change))
    errors = []
    for _ in range(round((CHANGE_AT_S + CHANGE_S + 8.0) / config.period_s)):
        clock.advance(config.period_s)
        vehicle.move_to(clock())
        points, targets, heading = slots(clock())
        fleet.put(keys.reference(LEADER), encode(reference_message(clock(), points, targets, heading, 0)))
        agent.tick()
        if clock() - t0 >= CHANGE_AT_S:
            pose = vehicle.pose
            assert pose is not None
            errors.append(math.hypot(pose.x_m - points.position_m[number][0], pose.y_m - points.position_m[number][1]))
    return np.array(errors)


def test_a_follower_on_a_late_vehicle_keeps_its_slot_through_a_change_only_with_the_model() -> None:
    plain, modelled = follower_error_m(False), follower_error_m(True)
    rms = {name: float(np.sqrt(np.mean(e**2))) for name, e in (("plain", plain), ("modelled", modelled))}
    assert rms["plain"] > 0.03, f"the paper's law alone on this vehicle: centimetres ({rms})"
    assert rms["modelled"] < 0.01 and modelled.max() < 0.03, f"through the model: millimetres ({rms})"


def test_a_follower_that_slips_keeps_its_slot_only_steering_by_its_course() -> None:
    """ArduRover's skid-steered rover runs 1.5° left of its heading on the circle, and 2 to 3° more per rad/s of
    turn (docs/ardurover.md): the law, told its heading, steers the wrong unicycle."""
    slip = (1.5, 2.5)
    by_heading = follower_error_m(True, "heading", slip)
    by_course = follower_error_m(True, "course", slip)
    rms = {name: float(np.sqrt(np.mean(e**2))) for name, e in (("heading", by_heading), ("course", by_course))}
    assert rms["heading"] > 0.015, f"steering by its heading: centimetres ({rms})"
    assert rms["course"] < 0.01, f"steering by its course: millimetres ({rms})"
