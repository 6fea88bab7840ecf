"""The in-process simulated vehicle: the ideal unicycle of `fleet.core.unicycle`, on the agent's clock."""

from __future__ import annotations

import numpy as np

from fleet.contract.bridge import Bridge, BridgeHealth, Clock, MeasuredPose
from fleet.core.unicycle import VehicleLimits, VehicleState, step


class SimBridge(Bridge):
    def __init__(self, start_pose: tuple[float, float, float], limits: VehicleLimits, clock: Clock) -> None:
        self._state = VehicleState.at(*(np.array([p]) for p in start_pose))
        self._limits = limits
        self._clock = clock
        self._command = (0.0, 0.0)
        self._t_s: float | None = None

    def start(self) -> None:
        self._t_s = self._clock()

    def _advance(self) -> float:
        now = self._clock()
        if self._t_s is None:
            self._t_s = now
        step(self._state, np.array([self._command[0]]), np.array([self._command[1]]), now - self._t_s, self._limits)
        self._t_s = now
        return now

    def send(self, v_mps: float, omega_radps: float) -> None:
        """The command holds from the last pose reading on: an agent reads, then commands, so the
        vehicle moves exactly as in the one-process simulator (and integrates once a period)."""
        self._command = (v_mps, omega_radps)

    def latest_pose(self) -> MeasuredPose:
        now = self._advance()
        s = self._state
        return MeasuredPose(
            now, float(s.x_m[0]), float(s.y_m[0]), float(s.theta_rad[0]), float(s.v_mps[0]), float(s.omega_radps[0])
        )

    def health(self) -> BridgeHealth:
        return BridgeHealth("ok", armed=True, mode="SIM")

    def stop(self) -> None:
        self.send(0.0, 0.0)
