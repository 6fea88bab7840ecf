"""A host's simulated vehicles as one array: the model of `bridges.sim.SimBridge`, stepped once a period.

A `SimBridge` integrates its one unicycle (`fleet.core.unicycle.step`) each time its pose is
read; a host of hundreds of them pays numpy's per-call cost hundreds of times a period. Here
the host's sim vehicles share one `VehicleState`: `advance()` integrates them all from the last
period to now under the commands held, and each robot keeps a `Bridge` of its own (`SimVehicle`)
that reads its row and writes its command, so the agents see the same contract and the same motion.
"""

from __future__ import annotations

import numpy as np

from bridges.sim import HEALTH
from fleet.contract.bridge import Bridge, BridgeHealth, Clock, MeasuredPose
from fleet.contract.kept import Kept
from fleet.core.arrays import Array
from fleet.core.unicycle import VehicleLimits, VehicleState, step


class SimFleet:
    """The simulated vehicles of one host, starting at `poses`, with the vehicle `limits` of the fleet;
    with `memory`, every vehicle's x, y, θ kept there as they drive (one file for the host)."""

    def __init__(
        self, poses: list[MeasuredPose], limits: VehicleLimits, clock: Clock, memory: Kept | None = None
    ) -> None:
        if not poses:
            raise ValueError("a sim fleet needs at least one vehicle")
        self.state = VehicleState(
            np.array([p.x_m for p in poses]),
            np.array([p.y_m for p in poses]),
            np.array([p.theta_rad for p in poses]),
            np.array([p.v_mps for p in poses]),
            np.array([p.omega_radps for p in poses]),
        )
        self.limits = limits
        self.clock = clock
        self.v_cmd_mps = np.zeros(len(poses))
        self.omega_cmd_radps = np.zeros(len(poses))
        self.t_s: float | None = None
        self.memory = memory
        self.vehicles = [SimVehicle(self, k) for k in range(len(poses))]

    def advance(self) -> float:
        """Integrate every vehicle from the last advance to now under its held command; returns now."""
        now = self.clock()
        if self.t_s is None:
            self.t_s = now
        step(self.state, self.v_cmd_mps, self.omega_cmd_radps, now - self.t_s, self.limits)
        self.t_s = now
        if self.memory is not None and now >= self.memory.due_s:
            s = self.state
            self.memory.save(now, *np.column_stack((s.x_m, s.y_m, s.theta_rad)).ravel().tolist())
        return now

    def pose_rows(self) -> Array:
        """Every vehicle's pose as of the last advance, one row each: t, x, y, θ, v, ω (a Pose's fields)."""
        s = self.state
        t = np.full(len(s.x_m), self.t_s if self.t_s is not None else 0.0)
        return np.column_stack((t, s.x_m, s.y_m, s.theta_rad, s.v_mps, s.omega_radps))


class SimVehicle(Bridge):
    """One vehicle of a `SimFleet`, behind the bridge contract: its pose as of the fleet's last advance."""

    def __init__(self, fleet: SimFleet, row: int) -> None:
        self.fleet = fleet
        self.row = row

    def start(self) -> None:
        if self.fleet.t_s is None:
            self.fleet.t_s = self.fleet.clock()

    def send(self, v_mps: float, omega_radps: float) -> None:
        """Held from the last advance on, as a `SimBridge` holds it from its last pose reading."""
        self.fleet.v_cmd_mps[self.row] = v_mps
        self.fleet.omega_cmd_radps[self.row] = omega_radps

    def latest_pose(self) -> MeasuredPose:
        fleet, k = self.fleet, self.row
        if fleet.t_s is None:
            fleet.advance()
        s = fleet.state
        return MeasuredPose(
            fleet.t_s,  # type: ignore[arg-type]
            float(s.x_m[k]),
            float(s.y_m[k]),
            float(s.theta_rad[k]),
            float(s.v_mps[k]),
            float(s.omega_radps[k]),
        )

    def health(self) -> BridgeHealth:
        return HEALTH

    def stop(self) -> None:
        self.send(0.0, 0.0)
