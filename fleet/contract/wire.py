"""The wire contract: key expressions, one pydantic model per payload, and the msgpack codec.

Payloads are msgpack maps in SI units, world frame ENU, θ counter-clockwise from +x, times in
UNIX seconds. Decoding never raises anything but `WireError`: a receiver counts the rejection,
keeps its last good state and goes on. Unknown extra fields are ignored so that newer senders
can add fields; missing fields, wrong types, NaN, infinities and absurd magnitudes are refused.

Keys, under `fleet/<name>/`:
- `pose/<level>/<i>/<j>`       Pose, each robot's measured pose at the control rate
- `reference/<level>/<i>/<j>`  Reference, the robot's virtual leader with its derivatives
- `alive/<level>/<i>/<j>`      liveliness token held by the robot's process
- `formation/<level>`          FormationMsg, full target of a formation change (also queryable)
- `mission`                    Mission, the fleet's start time, published by the leader (queryable)
- `status/<level>/<i>/<j>`     Status, the agent's health at about 2 Hz
- `teleop/<level>/<i>/<j>`     Teleop, a driver's (v, ω) for an external leader on a sim bridge
- `trace/<level>/<i>/<j>`      Trace, per-step timing, only from `fleet host --trace` (benchmarks)
"""

from __future__ import annotations

from typing import Annotated, Any, TypeVar

import msgpack
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from fleet.core.hierarchy import Label

# Magnitudes beyond these are not a robot's: a position a continent away, a speed of a jet.
MAX_POSITION_M = 1.0e7
MAX_SPEED_MPS = 1.0e3
MAX_ACCEL_MPS2 = 1.0e4
MAX_RATE_RADPS = 1.0e3
MAX_ANGLE_RAD = 1.0e6
MIN_TIME_S = 946_684_800.0  # 2000-01-01: anything earlier is a clock that was never set
MAX_TIME_S = 4_102_444_800.0  # 2100-01-01


def _bounded(limit: float) -> Any:
    return Field(ge=-limit, le=limit, allow_inf_nan=False)


Time = Annotated[float, Field(ge=MIN_TIME_S, le=MAX_TIME_S, allow_inf_nan=False)]
Position = Annotated[float, _bounded(MAX_POSITION_M)]
Speed = Annotated[float, _bounded(MAX_SPEED_MPS)]
Accel = Annotated[float, _bounded(MAX_ACCEL_MPS2)]
Rate = Annotated[float, _bounded(MAX_RATE_RADPS)]
Angle = Annotated[float, _bounded(MAX_ANGLE_RAD)]


class WireError(ValueError):
    """A payload that does not decode to its model."""


class Message(BaseModel):
    model_config = ConfigDict(strict=True, extra="ignore", frozen=True)


class Pose(Message):
    t: Time
    x: Position
    y: Position
    theta: Angle
    v: Speed
    omega: Rate


class Reference(Message):
    """A virtual leader: pose for tracking, velocity and acceleration for extrapolation and T."""

    t: Time
    x: Position
    y: Position
    vx: Speed
    vy: Speed
    ax: Accel
    ay: Accel
    theta: Angle
    v: Speed
    omega: Rate
    # The fleet leader's heading and its rates, handed down so "leader"-frame levels can turn.
    leader_theta: Angle = 0.0
    leader_omega: Rate = 0.0
    leader_domega: Annotated[float, _bounded(MAX_ACCEL_MPS2)] = 0.0


class FormationMsg(Message):
    """A formation command: the full target transform of one level, from `start` over `duration`."""

    phi: Angle
    alpha: Annotated[float, Field(gt=0.0, le=1.0e3, allow_inf_nan=False)]
    beta: Annotated[float, Field(gt=0.0, le=1.0e3, allow_inf_nan=False)]
    gamma: Annotated[float, _bounded(1.0e3)]
    start: Time
    duration: Annotated[float, Field(ge=0.0, le=86_400.0, allow_inf_nan=False)]


class Teleop(Message):
    """A driver's (v, ω) for a robot someone else drives (`[leader] path = "external"` in a sim)."""

    t: Time
    v: Speed
    omega: Rate


class Trace(Message):
    """One control step of one robot, for latency measurement (times are UNIX seconds)."""

    t: float  # the step's start: the `t` of the reference it published
    cmd: float  # just after the (v, ω) command was handed to the bridge
    src: int = -1  # robot number whose reference was used (-1: none, or the leader's own path)
    src_t: float = 0.0  # that reference's `t`
    src_rx: float = 0.0  # when that reference reached this process (0: not seen by the tracer)


class Mission(Message):
    """The fleet's start: t0 is when the leader set off (UNIX seconds)."""

    t0: Time


class Status(Message):
    t: Time
    state: str = Field(max_length=32)
    detail: str = Field(default="", max_length=200)
    tracking_error_m: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] = 0.0
    rejected: Annotated[int, Field(ge=0)] = 0
    bridge: str = Field(default="ok", max_length=16)
    """The bridge's state: ok, connecting, degraded or lost."""
    armed: bool = False
    mode: str = Field(default="", max_length=32)
    link_age_s: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] = 0.0
    missed_periods: Annotated[int, Field(ge=0)] = 0
    reference_from: str = Field(default="", max_length=16)
    """The ancestor whose virtual leader this robot's is built on ("" for the leader or none)."""


M = TypeVar("M", bound=Message)


def encode(message: Message) -> bytes:
    return msgpack.packb(message.model_dump(), use_bin_type=True)


def decode(model: type[M], payload: bytes) -> M:
    """The payload as `model`, or WireError saying why not."""
    try:
        data = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as error:  # msgpack raises several unrelated types for garbage
        raise WireError(f"not msgpack: {type(error).__name__}") from None
    if not isinstance(data, dict):
        raise WireError(f"not a map but {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as error:
        first = error.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or model.__name__
        raise WireError(f"{where}: {first['msg']}") from None


class Keys:
    """Key expressions of one fleet."""

    def __init__(self, fleet_name: str) -> None:
        self.prefix = f"fleet/{fleet_name}"

    def pose(self, label: Label) -> str:
        return f"{self.prefix}/pose/{label.key()}"

    def reference(self, label: Label) -> str:
        return f"{self.prefix}/reference/{label.key()}"

    def alive(self, label: Label) -> str:
        return f"{self.prefix}/alive/{label.key()}"

    def status(self, label: Label) -> str:
        return f"{self.prefix}/status/{label.key()}"

    def teleop(self, label: Label) -> str:
        return f"{self.prefix}/teleop/{label.key()}"

    def formation(self, level: int) -> str:
        return f"{self.prefix}/formation/{level}"

    @property
    def mission(self) -> str:
        return f"{self.prefix}/mission"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    def label_of(self, key: str) -> Label:
        """The robot label at the end of a per-robot key."""
        return Label.parse("/".join(key.rsplit("/", 3)[-3:]))
