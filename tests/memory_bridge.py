"""An in-memory vehicle and a virtual clock, for tests that drive an agent period by period.

`MemoryBridge` keeps the Bridge contract and nothing else: it records every (v, ω) sent,
reports the pose and health a test sets, and, when asked, moves its pose along the last
command (the unicycle's exact arc) so that a test can watch a robot go where it is steered.
"""

from __future__ import annotations

import numpy as np

from fleet.contract.bridge import Bridge, BridgeError, BridgeHealth, MeasuredPose
from fleet.core.unicycle import arc

T0 = 1_700_000_000.0  # a UNIX time the wire accepts


class VirtualClock:
    """Time that passes only when told to; a wall clock and a monotonic one alike."""

    def __init__(self, start_s: float = T0) -> None:
        self.now_s = start_s

    def __call__(self) -> float:
        return self.now_s

    def advance(self, dt_s: float) -> float:
        self.now_s += dt_s
        return self.now_s


class MemoryBridge(Bridge):
    """A vehicle in memory: commands recorded, pose and health as set."""

    def __init__(self, pose: MeasuredPose | None = None, health: BridgeHealth | None = None) -> None:
        self.pose = pose
        self.health_now = health or BridgeHealth("ok", armed=True, mode="GUIDED")
        self.commands: list[tuple[float, float]] = []
        self.started = False
        self.stopped = False

    def start(self) -> None:
        self.started = True

    def send(self, v_mps: float, omega_radps: float) -> None:
        if self.stopped:
            raise BridgeError("send after stop")
        self.commands.append((v_mps, omega_radps))

    def latest_pose(self) -> MeasuredPose | None:
        return self.pose

    def health(self) -> BridgeHealth:
        return self.health_now

    def stop(self) -> None:
        self.stopped = True

    @property
    def last_command(self) -> tuple[float, float] | None:
        return self.commands[-1] if self.commands else None

    def place(self, t_s: float, x_m: float, y_m: float, theta_rad: float, v_mps: float = 0.0) -> None:
        """Set the measured pose (at rest unless `v_mps` is given)."""
        self.pose = MeasuredPose(t_s, x_m, y_m, theta_rad, v_mps, 0.0)

    def move_to(self, t_s: float) -> None:
        """Carry the pose to `t_s` along the last command, as an ideal vehicle would, and measure it."""
        if self.pose is None:
            raise ValueError("place the vehicle before moving it")
        v, omega = self.last_command or (0.0, 0.0)
        p = self.pose
        x, y, theta = arc(
            np.array([p.x_m]), np.array([p.y_m]), np.array([p.theta_rad]), np.array([v]), np.array([omega]), t_s - p.t_s
        )
        self.pose = MeasuredPose(t_s, float(x[0]), float(y[0]), float(theta[0]), v, omega)
