"""The wire contract: key expressions, one pydantic model per payload, and the msgpack codec.

Payloads are msgpack maps in SI units, world frame ENU, θ counter-clockwise from +x, times in
UNIX seconds. Decoding never raises anything but `WireError`: a receiver counts the rejection,
keeps its last good state and goes on. Unknown extra fields are ignored so that newer senders
can add fields; missing fields, wrong types, NaN, infinities and absurd magnitudes are refused.

Keys and what each carries: `fleet.contract.keys`.
"""

from __future__ import annotations

import math
import re
import struct
from enum import StrEnum
from typing import Annotated, Any, NamedTuple, TypeVar

import msgpack
import shapely
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from fleet.contract.keys import parse_key
from fleet.core.formation import Heading
from fleet.core.planner.replanner import Decision
from fleet.core.virtual_leader import Kinematics, UnicyclePose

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
TimeOrUnset = Annotated[float, Field(ge=0.0, le=MAX_TIME_S, allow_inf_nan=False)]
"""A time that may be 0.0 for "not known"."""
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


def reference_message(
    t_s: float, point: Kinematics, pose: UnicyclePose, heading: Heading, n: int | None = None
) -> Reference:
    """The Reference of a virtual leader at t: of one robot, or of robot `n` of a batch."""
    position, velocity, acceleration = point.position_m, point.velocity_mps, point.acceleration_mps2
    theta, v, omega = pose.theta_rad, pose.v_mps, pose.omega_radps
    if n is not None:
        position, velocity, acceleration = position[n], velocity[n], acceleration[n]
        theta, v, omega = theta[n], v[n], omega[n]
    return Reference(
        t=t_s,
        x=float(position[0]),
        y=float(position[1]),
        vx=float(velocity[0]),
        vy=float(velocity[1]),
        ax=float(acceleration[0]),
        ay=float(acceleration[1]),
        theta=float(theta),
        v=float(v),
        omega=float(omega),
        leader_theta=float(heading.theta_rad),
        leader_omega=float(heading.omega_radps),
        leader_domega=float(heading.domega_radps2),
    )


class FormationMsg(Message):
    """A formation command: the full target transform of one level, from `start` over `duration`."""

    phi: Angle
    alpha: Annotated[float, Field(gt=0.0, le=1.0e3, allow_inf_nan=False)]
    beta: Annotated[float, Field(gt=0.0, le=1.0e3, allow_inf_nan=False)]
    gamma: Annotated[float, _bounded(1.0e3)]
    start: Time
    duration: Annotated[float, Field(ge=0.0, le=86_400.0, allow_inf_nan=False)]
    by: Annotated[str, Field(max_length=64)] = ""
    """Who issued it (`operator`, `robot-0-0-0`); signed with `sig` when `[security]` is on."""
    sig: Annotated[str, Field(max_length=128, pattern="^[0-9a-f]*$")] = ""
    """Ed25519 signature (hex) of the commander key over the command (fleet.contract.command_signing)."""


SCHEDULE_LEAD_S = 1.0
"""The leader publishes a scheduled formation command this long before it starts (so that every
robot holds it in time); the one-process simulator records it at the same moment."""


class Teleop(Message):
    """A driver's (v, ω) for a robot someone else drives (`[leader] path = "external"` in a sim)."""

    t: Time
    v: Speed
    omega: Rate


class Trace(Message):
    """One control step of one robot, for latency measurement (times are UNIX seconds)."""

    t: Time  # the step's start: the `t` of the reference it published
    cmd: Time  # just after the (v, ω) command was handed to the bridge
    src: Annotated[int, Field(ge=-1)] = -1  # robot number whose reference was used (-1: none, or the leader's own path)
    src_t: TimeOrUnset = 0.0  # that reference's `t`
    src_rx: TimeOrUnset = 0.0  # when that reference reached this process (0: not seen by the tracer)


XY = Annotated[list[Position], Field(min_length=2, max_length=2)]
"""A point [x, y] (a list: msgpack has no tuples)."""


class Obstacle(Message):
    """Something not in the fleet that robots keep clear of: a disc at (x, y), world frame ENU, at time t;
    or, with `points`, the polygon of those corners (x, y being any point of it, radius_m 0).

    Receivers keep it while it is younger than `OBSTACLE_KEEP_S` (publishers repeat it at 10 Hz).
    """

    t: Time
    x: Position
    y: Position
    radius_m: Annotated[float, Field(ge=0.0, le=1.0e4, allow_inf_nan=False)]
    points: Annotated[list[XY], Field(max_length=1024)] | None = None
    """A simple polygon's corners in order (at least 3): an extension; receivers without it see the disc."""

    @model_validator(mode="after")
    def _polygon(self) -> Obstacle:
        if self.points is not None:
            polygon = shapely.Polygon(self.points) if len(self.points) >= 3 else None
            if polygon is None or not polygon.is_valid or polygon.area <= 0.0:
                raise ValueError("points: a polygon obstacle needs at least 3 corners of a simple polygon")
        return self


OBSTACLE_KEEP_S = 2.0
"""An obstacle not heard for this long is gone."""


class Mission(Message):
    """The fleet's start: t0 is when the leader set off (UNIX seconds)."""

    t0: Time


class PlanCommand(FormationMsg):
    """One formation command a plan issued: the `FormationMsg` it published, and its level."""

    level: Annotated[int, Field(ge=1, le=1000)]


class Plan(Message):
    """A decision of the leader's formation planner (docs/planning.md), on `plan` when it changes something."""

    t: Time
    state: str = Field(max_length=32)
    """clear, reshaping, returning, approaching or blocked."""
    reason: str = Field(default="", max_length=300)
    commands: Annotated[list[PlanCommand], Field(max_length=1000)] = []
    clearance_m: Annotated[float, Field(allow_inf_nan=False)] | None = None
    """The tightest slot-to-obstacle clearance along the horizon under the decision (None: no obstacle)."""
    rate: Annotated[float, Field(ge=0.0, le=1.0)] = 1.0
    """The rate the leader drives its path at from this decision on (0: stopping)."""
    searched: Annotated[int, Field(ge=0)] = 0
    compute_s: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] = 0.0
    slots_ahead: Annotated[list[XY], Field(max_length=10_000)] = []
    """Where the slots will be when the decided transition ends."""


def plan_message(decision: Decision, compute_s: float = 0.0) -> Plan:
    """A planner's decision as it goes on the wire (and into a recording)."""
    return Plan(
        t=decision.t_s,
        state=decision.state,
        reason=decision.reason[:300],
        commands=[
            PlanCommand(
                level=level,
                phi=c.target.phi,
                alpha=c.target.alpha,
                beta=c.target.beta,
                gamma=c.target.gamma,
                start=c.start_s,
                duration=c.duration_s,
                by="planner",
            )
            for level, c in decision.commands
        ],
        clearance_m=decision.clearance_m if math.isfinite(decision.clearance_m) else None,
        rate=1.0 if decision.rate is None else decision.rate,
        searched=decision.searched,
        compute_s=compute_s,
        slots_ahead=[[float(x), float(y)] for x, y in decision.slots_ahead[:10_000]],
    )


class RobotState(StrEnum):
    """What an agent is doing, as its Status says it (the wire carries the value)."""

    STARTING = "starting"
    WAITING = "waiting"  # holding still: no reference yet, or the fleet has not set off
    RUNNING = "running"
    PAUSED = "paused"  # the leader, its fleet out of sight
    DEGRADED = "degraded"  # tracking, but the bridge reports trouble
    STALE = "stale"  # its reference is too old: stopped
    NO_POSE = "no-pose"  # no pose from its vehicle: stopped
    NO_TIME = "no-time"  # no fleet time, or looser than [time] max_uncertainty_s: stopped
    EXTERNAL = "external"  # an external leader, driven by someone else
    BLOCKED = "blocked"  # the leader, stopped short of what no formation shape can pass (docs/planning.md)
    STOPPED = "stopped"


DEGRADED_STATES = frozenset({RobotState.DEGRADED, RobotState.STALE, RobotState.NO_POSE, RobotState.NO_TIME})
"""States in which a robot is not tracking as it should."""


class Status(Message):
    t: Time
    state: str = Field(max_length=32)
    """A `RobotState` value; a string on the wire, so that newer agents may add states."""
    detail: str = Field(default="", max_length=200)
    tracking_error_m: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] = 0.0
    rejected: Annotated[int, Field(ge=0)] = 0
    bridge: str = Field(default="ok", max_length=16)
    """The bridge's state: ok, connecting, degraded or lost."""
    armed: bool = False
    mode: str = Field(default="", max_length=32)
    link_age_s: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] = 0.0
    missed_periods: Annotated[int, Field(ge=0)] = 0
    """Control periods the robot's loop skipped because an overrun passed them wholly (a late one is stepped)."""
    periods: Annotated[int, Field(ge=0)] = 0
    """Control periods it stepped since it started: over two statuses, its step rate."""
    reference_from: str = Field(default="", max_length=16)
    """The ancestor whose virtual leader this robot's is built on ("" for the leader or none)."""
    clock_offset_s: Annotated[float, Field(ge=-1.0e10, le=1.0e10, allow_inf_nan=False)] = 0.0
    """How far the robot's wall clock is ahead of fleet time (docs/fleet-time.md)."""
    clock_uncertainty_s: Annotated[float, Field(ge=0.0, le=1.0e6, allow_inf_nan=False)] = 0.0
    """The bound on the robot's fleet time error (0 with `[time] source = "system"`)."""
    safety_active: bool = False
    """The safety filter changed the robot's last command (docs/safety.md)."""
    closest_m: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] | None = None
    """The nearest robot centre or obstacle edge the safety layer sees (None: none within its radius, or off)."""
    restarts: Annotated[int, Field(ge=0)] = 0
    """How many times `fleet launch` has started this robot's process again after it failed."""


class Liveliness(Message):
    """A recorded liveliness change of a robot's token: `alive` is False when it went away."""

    t: Time
    alive: bool


class Batch(Message):
    """What one process put in one period, for watchers: each of its robots' pose and reference payloads
    as they were put on `pose/...` and `reference/...`, keyed by the robot's label (`L/I/J`). A process
    puts it on `batch/<its first robot>` only while someone subscribes there (a recorder, a viewer), so
    that watching a fleet costs the router a message a process a period, not two a robot. Only the
    robots of the process's own group (`host_groups`) may be in it: a receiver refuses any other."""

    t: Time
    """When the process put it (its own clock)."""
    pose: dict[str, bytes] = Field(default_factory=dict)
    reference: dict[str, bytes] = Field(default_factory=dict)


def encode_batch(t: float, poses: dict[str, bytes], references: dict[str, bytes]) -> bytes:
    """`encode(Batch(t=t, pose=poses, reference=references))` without the model: the payloads in it were
    checked when they were encoded, and a host of 250 robots puts one every period."""
    if type(t) is not float or not MIN_TIME_S <= t <= MAX_TIME_S:
        return encode(Batch(t=t, pose=poses, reference=references))
    return msgpack.packb({"t": t, "pose": poses, "reference": references}, use_bin_type=True)


# The payload model of each key family (`fleet/<name>/<family>/...`) that carries messages.
MODELS: dict[str, type[Message]] = {
    "pose": Pose,
    "cell": Pose,  # a pose's copy under its spatial cell (docs/safety.md)
    "reference": Reference,
    "formation": FormationMsg,
    "mission": Mission,
    "obstacle": Obstacle,
    "plan": Plan,
    "status": Status,
    "teleop": Teleop,
    "trace": Trace,
    "batch": Batch,
}


def model_for_key(key: str) -> type[Message] | None:
    """The payload model of a fleet key, or None for a key that carries none (or is not a fleet's)."""
    parsed = parse_key(key)
    return None if parsed is None else MODELS.get(parsed.kind)


M = TypeVar("M", bound=Message)


def encode(message: Message) -> bytes:
    return msgpack.packb(message.model_dump(), use_bin_type=True)


# The fields of the payloads every robot puts every period, in the models' order, with their bounds:
# `encode_fields` packs them without building a model, and falls back to the model (and its error)
# for any value outside them, so the bytes and the refusals are the same as `encode(Model(...))`.
_TIME = (MIN_TIME_S, MAX_TIME_S)
_POSITION, _SPEED, _ACCEL = (
    (-MAX_POSITION_M, MAX_POSITION_M),
    (-MAX_SPEED_MPS, MAX_SPEED_MPS),
    (-MAX_ACCEL_MPS2, MAX_ACCEL_MPS2),
)
_RATE, _ANGLE = (-MAX_RATE_RADPS, MAX_RATE_RADPS), (-MAX_ANGLE_RAD, MAX_ANGLE_RAD)
FAST_FIELDS: dict[type[Message], tuple[tuple[str, tuple[float, float]], ...]] = {
    Pose: (("t", _TIME), ("x", _POSITION), ("y", _POSITION), ("theta", _ANGLE), ("v", _SPEED), ("omega", _RATE)),
    Reference: (
        ("t", _TIME),
        ("x", _POSITION),
        ("y", _POSITION),
        ("vx", _SPEED),
        ("vy", _SPEED),
        ("ax", _ACCEL),
        ("ay", _ACCEL),
        ("theta", _ANGLE),
        ("v", _SPEED),
        ("omega", _RATE),
        ("leader_theta", _ANGLE),
        ("leader_omega", _RATE),
        ("leader_domega", _ACCEL),
    ),
}


def encode_fields(model: type[Message], values: tuple[float, ...]) -> bytes:
    """`encode(model(**fields))` for a model of FAST_FIELDS given its values in order, without pydantic's
    cost on the hot path (a robot puts a pose and a reference every period); same bytes, same errors."""
    layout = _LAYOUTS[model]
    if len(values) == len(layout.names):
        for value, (low, high) in zip(values, layout.bounds):  # noqa: B905 (lengths checked above)
            if type(value) is not float or not low <= value <= high:  # NaN fails both comparisons
                break
        else:
            return layout.write(values)
    return encode(model(**dict(zip(layout.names, values, strict=False))))


_FAST = {model: (tuple(n for n, _ in fields), tuple(b for _, b in fields)) for model, fields in FAST_FIELDS.items()}


class ReferenceValues(NamedTuple):
    """A Reference read on the hot path (`decode_reference`): the model's fields, already checked."""

    t: float
    x: float
    y: float
    vx: float
    vy: float
    ax: float
    ay: float
    theta: float
    v: float
    omega: float
    leader_theta: float
    leader_omega: float
    leader_domega: float


ReferenceLike = Reference | ReferenceValues
"""What a robot keeps of an ancestor's reference: the model, or its values read on the hot path."""


class _Layout:
    """The exact bytes `encode_fields` writes for a model: a map of its fields in order, each a short
    string and a float64 (msgpack's fixmap, fixstr and float 64). Everything but the floats is the same
    in every payload (`skeleton`): a payload is read by matching it whole against the skeleton and
    unpacking the floats alone (no object made for a key), and written by one pack of the keys and the
    floats: a few C calls each way, where msgpack builds and walks a map. On the cold caches an agent's
    period runs on, each object a period touches is a cost that shows."""

    def __init__(self, model: type[Message]) -> None:
        self.names, self.bounds = _FAST[model]
        keys = [bytes([0xA0 | len(name)]) + name.encode() + b"\xcb" for name in self.names]  # fixstr, float 64
        keys[0] = bytes([0x80 | len(self.names)]) + keys[0]  # the fixmap's header before the first key
        self.floats = struct.Struct(">" + "".join(f"{len(key)}xd" for key in keys))
        """The floats alone, the rest skipped."""
        self.size = self.floats.size
        self.skeleton = re.compile(b"".join(re.escape(key) + b".{8}" for key in keys), re.DOTALL)
        """Everything but the floats, which may be any eight bytes."""
        self._whole = struct.Struct(">" + "".join(f"{len(key)}sd" for key in keys))
        self._parts: list[bytes | float] = [part for key in keys for part in (key, 0.0)]
        """Each key and a float after it: `write` puts the values in the floats' places."""

    def read(self, payload: bytes) -> tuple[float, ...] | None:
        """The floats of a payload laid out exactly so, every one within its field's bounds; else None."""
        if len(payload) != self.size or self.skeleton.fullmatch(payload) is None:
            return None
        values: tuple[float, ...] = self.floats.unpack(payload)
        for value, (low, high) in zip(values, self.bounds):  # noqa: B905 (one per field by the layout)
            if not low <= value <= high:  # NaN fails both comparisons
                return None
        return values

    def write(self, values: tuple[float, ...]) -> bytes:
        """The payload of `values`: floats within their bounds, in the fields' order (the caller checks)."""
        parts = self._parts.copy()
        parts[1::2] = values
        return self._whole.pack(*parts)


_LAYOUTS = {model: _Layout(model) for model in FAST_FIELDS}
_REFERENCE_LAYOUT = _LAYOUTS[Reference]


def read_fields(model: type[Message], payload: bytes) -> tuple[float, ...] | None:
    """The field values (FAST_FIELDS order) of a payload of a FAST_FIELDS model laid out exactly as
    `encode_fields` writes it, each within its bounds; None for any other payload or model (then
    `decode` says whether it is one at all). A recorder reads every pose and reference so."""
    layout = _LAYOUTS.get(model)
    return None if layout is None else layout.read(payload)


def decode_reference(payload: bytes) -> ReferenceLike:
    """`decode(Reference, payload)` for the hot path. A payload laid out exactly as `encode_fields`
    writes it, every value a float within its field's bounds, is read into `ReferenceValues` without
    msgpack's map or pydantic's validator, a large share of an agent's period when it runs on cold
    caches (a period's work is about six times its warm cost in a fleet of processes). Any other
    payload (another encoder's layout, ints, an older sender's missing fields, a value out of bounds,
    garbage) goes through `decode`, which accepts it or says why not."""
    values = _REFERENCE_LAYOUT.read(payload)
    if values is not None:
        return tuple.__new__(ReferenceValues, values)  # `_make` without its Python frame: read has counted them
    return decode(Reference, payload)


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
