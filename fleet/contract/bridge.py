"""The bridge contract every vehicle link implements.

An agent starts its bridge, sends (v, ω) at the control rate, reads the latest measured pose
with the time it was measured, watches the bridge's health, and stops it. Times are UNIX
seconds from the clock the bridge was given, so tests can run a bridge on virtual time.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field

Clock = Callable[[], float]


class BridgeError(RuntimeError):
    """The vehicle cannot be reached or refuses to be driven; the message says which and why."""


@dataclass(frozen=True)
class MeasuredPose:
    """A vehicle's pose in the fleet frame (ENU, θ counter-clockwise from +x), when measured."""

    t_s: float
    x_m: float
    y_m: float
    theta_rad: float
    v_mps: float
    omega_radps: float
    course_rad: float | None = None
    """The direction it moves over ground, when it moves fast enough to tell (a skid-steered vehicle slips, so
    its course is not quite its heading); None: not measured, or too slow."""


@dataclass(frozen=True)
class BridgeHealth:
    """What the bridge knows of its vehicle; `state` is one of ok, connecting, degraded, lost."""

    state: str
    armed: bool = False
    mode: str = ""
    link_age_s: float = 0.0
    detail: str = ""
    extra: dict[str, float] = field(default_factory=dict)
    """Counters of the bridge's own (the MAVLink bridge: connects, losses, signed and unsigned received)."""

    @property
    def ok(self) -> bool:
        return self.state == "ok"


class Bridge(ABC):
    """A link to one vehicle."""

    @abstractmethod
    def start(self) -> None:
        """Connect and make the vehicle ready to be driven; raise BridgeError if it cannot be."""

    @abstractmethod
    def send(self, v_mps: float, omega_radps: float) -> None:
        """Command forward speed (m/s, negative reverses) and turn rate (rad/s, positive left)."""

    @abstractmethod
    def latest_pose(self) -> MeasuredPose | None:
        """The newest pose the vehicle reported, or None before the first."""

    @abstractmethod
    def health(self) -> BridgeHealth: ...

    @abstractmethod
    def stop(self) -> None:
        """Stop the vehicle (zero speed, then whatever the bridge's stop policy says) and close."""
