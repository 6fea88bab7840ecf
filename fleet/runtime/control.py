"""The control step of one robot: its measured pose and its chosen reference become a command.

A follower's reference is built from its nearest fresh ancestor's (`FollowerReference`). The
step then decides: no reference (none yet, or too old) holds the robot still; no pose from the
vehicle holds it still; a reference at rest before the leader has set off holds it still;
otherwise the law C steers it onto its reference, from its pose carried to now.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from fleet.config import FleetConfig
from fleet.contract.bridge import Bridge, MeasuredPose
from fleet.contract.wire import RobotState
from fleet.core.hierarchy import Hierarchy
from fleet.core.steering import REST_RATE_RADPS, REST_SPEED_MPS, steer_one
from fleet.core.unicycle import arc_one
from fleet.runtime.link import Counters, FleetLink
from fleet.runtime.references import Chosen, ReferenceSource
from fleet.runtime.safety_layer import SafetyLayer
from fleet.runtime.vehicle_response import VehicleResponse

log = logging.getLogger(__name__)

MAX_POSE_EXTRAPOLATION_S = 0.5


def extrapolated_pose(pose: MeasuredPose, now_s: float) -> tuple[float, float, float]:
    """The measured pose carried to now along its own arc (measurements arrive a little late)."""
    dt = min(max(now_s - pose.t_s, 0.0), MAX_POSE_EXTRAPOLATION_S)
    if dt < 1e-4:  # under 0.1 mm at the speeds of a ground robot
        return pose.x_m, pose.y_m, pose.theta_rad
    return arc_one(pose.x_m, pose.y_m, pose.theta_rad, pose.v_mps, pose.omega_radps, dt)


class FollowerReference:
    """A follower's reference: from its nearest living, fresh ancestor, saying when that changes."""

    def __init__(self, source: ReferenceSource, hierarchy: Hierarchy) -> None:
        self.source = source
        self.hierarchy = hierarchy
        self.number: int | None = None
        """The robot whose virtual leader this one's was built on in the last period."""

    def choose(self, now_s: float, pose: MeasuredPose | None) -> Chosen | None:
        actual = None
        parent_pose = self.source.parent_pose
        if parent_pose is not None and self.source.fresh(parent_pose.t, now_s):
            p = parent_pose
            x, y, _ = extrapolated_pose(MeasuredPose(p.t, p.x, p.y, p.theta, p.v, p.omega), now_s)
            actual = np.array([x, y])
        chosen = self.source.choose(now_s, actual)
        number = None if chosen is None else chosen.source
        if number != self.number and number is not None:
            self._say_source(number)
        self.number = number
        return chosen

    def _say_source(self, number: int) -> None:
        robots = self.hierarchy.robots
        if number != self.source.parent:
            parent = robots[self.source.parent]  # type: ignore[index]
            heard = self.source.parent in self.source.latest
            (log.warning if heard else log.info)(
                "reference from %s, standing in for %s%s",
                robots[number].label,
                parent.label,
                "" if heard else " (not heard yet)",
            )
        elif self.number is not None:
            log.info("reference from %s again", robots[number].label)


class Control:
    """Turns the chosen reference into the vehicle's (v, ω), and says what the robot is doing."""

    def __init__(
        self, config: FleetConfig, bridge: Bridge, link: FleetLink, source: ReferenceSource, counters: Counters
    ) -> None:
        self.bridge = bridge
        self.link = link
        self.source = source
        self.counters = counters
        self.gains = config.gains.build()
        self.rest = config.rest.build()
        self.stale_after_s = config.fleet.stale_after_s
        self.hierarchy = config.hierarchy
        self.state = RobotState.STARTING
        self.detail = ""
        self.last_error_m = 0.0
        bridge_table = config.bridge
        self.response = VehicleResponse(
            bridge_table.trim_s,
            bridge_table.lead_s,
            config.robot.max_speed_mps,
            config.robot.max_omega_radps,
            bridge_table.speed_lag_s,
            bridge_table.turn_lag_s,
            self.gains,
        )
        """A real vehicle's trim and response model (all off by default: the paper's law)."""
        self.steer_by_course = bridge_table.steer_by == "course"
        self.safety: SafetyLayer | None = None
        """The collision-safety filter between the law and the vehicle (set by the agent when `[safety]` is on)."""

    def measure(self) -> MeasuredPose | None:
        """The vehicle's newest pose, published for whoever watches (and the robots below)."""
        pose = self.bridge.latest_pose()
        if pose is not None:
            payload = self.link.publish_pose(pose)
            if self.safety is not None:  # the same bytes under its spatial cell, for the neighbours' safety layers
                self.safety.share(payload, pose.x_m, pose.y_m)
        return pose

    def command(self, now: float, pose: MeasuredPose | None, chosen: Chosen | None) -> None:
        """Publish the reference and drive the vehicle onto it, or hold it still and say why."""
        if chosen is None and self.link.is_leader:
            self._hold(RobotState.WAITING, "asking whether the fleet is under way", "holding still until it knows")
            return
        if chosen is None:
            self.counters.stale_periods += 1
            latest = self.source.latest
            newest = max(latest, key=lambda n: latest[n].t, default=None)
            if newest is None:
                parent = self._label(self.source.parent)
                self._hold(
                    RobotState.WAITING, f"no reference yet from {parent}", "holding still until a reference arrives"
                )
            else:
                age_s = now - latest[newest].t
                self._hold(
                    RobotState.STALE,
                    f"reference stale: the newest, from {self._label(newest)}, is {age_s:.2f} s old",
                    f"stopping the robot (newest reference {age_s:.2f} s old)",
                )
            return
        self.link.publish_reference(now, chosen)
        if pose is None:
            self._hold(RobotState.NO_POSE, "no pose from vehicle", "stopping the robot (no pose from the vehicle yet)")
            return
        f = chosen.floats  # one robot: the law in plain floats (steer_one), as the batched core
        if f is not None:
            reference = (f[0], f[1], f[6], f[7], f[8])
        else:
            p = chosen.pose
            reference = (float(p.x_m), float(p.y_m), float(p.theta_rad), float(p.v_mps), float(p.omega_radps))
        if self.link.mission_t0 is None and abs(reference[3]) < REST_SPEED_MPS and abs(reference[4]) < REST_RATE_RADPS:
            self._hold(RobotState.WAITING, self._waiting_for(), "holding still until the leader sets off")
            return
        if self.steer_by_course and pose.course_rad is not None:
            pose = dataclasses.replace(pose, theta_rad=pose.course_rad)  # the unicycle that it moves as
        x, y, theta = extrapolated_pose(pose, now)
        v_mps, omega_radps, error_m = steer_one(x, y, theta, reference, self.gains, self.rest)
        response = self.response
        if response.models:  # steer where the vehicle and its slot will be when the command acts, through its lags
            ahead = self._reference_ahead(chosen, reference, now + response.lead_s)
            predicted = response.predicted_pose(pose, now)
            v_law, omega_law, _ = steer_one(*predicted, ahead, self.gains, self.rest)
            v_mps, omega_radps = response.undo_lag(now, v_law, omega_law)
        moving = abs(reference[3]) >= REST_SPEED_MPS or abs(reference[4]) >= REST_RATE_RADPS
        if response.trim_s > 0.0 and moving:  # learnt from plain tracking only (not while the filter acted last)
            learn = self.safety is None or not self.safety.active
            trim_v, trim_omega = response.trim(now, (x, y, theta), reference, learn)
            v_mps, omega_radps = v_mps + trim_v, omega_radps + trim_omega
        held = ""
        if self.safety is not None:  # the nominal's own floats when nothing conflicts
            v_mps, omega_radps = self.safety.filter(now, x, y, theta, v_mps, omega_radps)
            if self.safety.active:
                held = f"held by the safety filter against {self.safety.holder(x, y)}"
        self.bridge.send(v_mps, omega_radps)
        response.sent(now, v_mps, omega_radps)
        self.last_error_m = error_m
        health = self.bridge.health()
        ok = health.ok
        state = RobotState.PAUSED if chosen.paused else RobotState.RUNNING if ok else RobotState.DEGRADED
        if chosen.blocked and ok:
            state = RobotState.BLOCKED
        if state != self.state:
            log.info("%s: tracking %s", state, "the leader's path" if self.link.is_leader else "its virtual leader")
        if not ok and health.detail != self.detail and health.detail:
            log.warning("%s: %s", state, health.detail)  # why it does not move as it should, once per change
        if state == RobotState.BLOCKED:
            detail = chosen.blocked
        else:
            detail = held if ok else health.detail
        self.state, self.detail = state, detail

    def _reference_ahead(
        self, chosen: Chosen, reference: tuple[float, float, float, float, float], t_s: float
    ) -> tuple[float, float, float, float, float]:
        """The virtual leader (x, y, θ, v̄, ω̄) at `t_s`: built again on the same ancestor's reference, with this
        robot's levels' F then (exact through a formation change); the leader's own carried at its acceleration."""
        source = self.source
        if chosen.source is not None and chosen.source in source.latest:
            actual = None
            parent = source.parent_pose
            if parent is not None and source.fresh(parent.t, t_s):
                p = MeasuredPose(parent.t, parent.x, parent.y, parent.theta, parent.v, parent.omega)
                actual = np.array(extrapolated_pose(p, t_s)[:2])
            f = source.at(chosen.source, t_s, actual).floats
            if f is not None:
                return f[0], f[1], f[6], f[7], f[8]
        f = chosen.floats
        if f is not None:
            point = (f[2], f[3], f[4], f[5])
        else:
            k = chosen.point
            velocity, acceleration = k.velocity_mps.reshape(-1), k.acceleration_mps2.reshape(-1)
            point = (float(velocity[0]), float(velocity[1]), float(acceleration[0]), float(acceleration[1]))
        return self.response.ahead(reference, point)

    def _label(self, number: int | None) -> str:
        return "nobody" if number is None else str(self.hierarchy.robots[number].label)

    def _waiting_for(self) -> str:
        """Whom a robot at rest before the start waits for: the leader, the robots it has not seen come up."""
        if not self.link.is_leader:
            return f"waiting for the leader {self._label(0)} to set off"
        alive = self.link.liveliness.alive()
        missing = [str(r.label) for r in self.hierarchy.robots if r.label not in alive]
        if not missing:
            return "waiting for the fleet to start"
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        return f"waiting for {shown} to come up"

    def hold_without_time(self, detail: str) -> None:
        """No fleet time within its bound: hold still rather than drive on a guess."""
        self._hold(RobotState.NO_TIME, detail, f"stopping the robot ({detail})")

    def _hold(self, state: RobotState, detail: str, message: str) -> None:
        self.bridge.send(0.0, 0.0)
        self.response.held()
        if state != self.state:
            (log.info if state == RobotState.WAITING else log.warning)("%s: %s", state, message)
        self.state, self.detail = state, detail
