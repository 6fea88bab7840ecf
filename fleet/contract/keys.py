"""Every zenoh key of one fleet, built and parsed in one place.

Keys, under `fleet/<name>/`:
- `pose/<level>/<i>/<j>`       Pose, each robot's measured pose at the control rate
- `reference/<level>/<i>/<j>`  Reference, the robot's virtual leader with its derivatives
- `alive/<level>/<i>/<j>`      liveliness token held by the robot's process
- `status/<level>/<i>/<j>`     Status, the agent's health at about 2 Hz
- `teleop/<level>/<i>/<j>`     Teleop, a driver's (v, ω) for an external leader on a sim bridge
- `trace/<level>/<i>/<j>`      Trace, per-step timing, only from `fleet host --trace` (benchmarks)
- `formation/<level>`          FormationMsg, full target of a formation change (also queryable)
- `mission`                    Mission, the fleet's start time, published by the leader (queryable)
- `time`                       TimeQuery/TimeReply, fleet time, answered by every router (queryable)
- `obstacle/<id>`              Obstacle, a disc (or a polygon) robots keep clear of, repeated while it stands
- `plan`                       Plan, the leader's formation planner's decisions (docs/planning.md)
- `cell/<cx>/<cy>/<level>/<i>/<j>`  Pose, the same payload as `pose/...` again, under the spatial cell the robot is
                               in (safety on): a robot's safety layer hears only the cells around it (docs/safety.md)
- `tools/<name>`               liveliness tokens of tools (a recorder, a viewer)
- `batch/<level>/<i>/<j>`      Batch, every pose and reference a process put in one period, named for its first
                               robot; put only while a watcher subscribes (README, "Seeing the fleet")
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from fleet.core.hierarchy import Label

RobotKind = Literal["pose", "reference", "alive", "status", "teleop", "trace"]
ROBOT_KINDS: tuple[RobotKind, ...] = ("pose", "reference", "alive", "status", "teleop", "trace")
"""Key families with one key per robot, `<kind>/<level>/<i>/<j>`."""
PROCESS_KINDS: tuple[str, ...] = ("batch",)
"""Key families with one key per process, named for its first robot: `<kind>/<level>/<i>/<j>`."""
BATCHED_KINDS: tuple[RobotKind, ...] = ("pose", "reference")
"""The per-robot families a process's batch carries too (watchers take them from there)."""


@dataclass(frozen=True)
class ParsedKey:
    """What a key names: its family, and the robot (per-robot keys) or level (`formation/<level>`)."""

    fleet: str
    kind: str
    label: Label | None = None
    level: int | None = None
    cell: tuple[int, int] | None = None
    """The spatial cell (cx, cy) of a `cell/...` key."""


class Keys:
    """Key expressions of one fleet."""

    def __init__(self, fleet_name: str) -> None:
        self.fleet_name = fleet_name
        self.prefix = f"fleet/{fleet_name}"

    # ----- one robot's keys ---------------------------------------------------------------
    def robot(self, kind: RobotKind, label: Label) -> str:
        return f"{self.prefix}/{kind}/{label.key()}"

    def pose(self, label: Label) -> str:
        return self.robot("pose", label)

    def reference(self, label: Label) -> str:
        return self.robot("reference", label)

    def alive(self, label: Label) -> str:
        return self.robot("alive", label)

    def status(self, label: Label) -> str:
        return self.robot("status", label)

    def teleop(self, label: Label) -> str:
        return self.robot("teleop", label)

    def trace(self, label: Label) -> str:
        return self.robot("trace", label)

    def batch(self, first: Label) -> str:
        """The key of the watchers' batch of the process whose first robot is `first`."""
        return f"{self.prefix}/batch/{first.key()}"

    # ----- the fleet's keys ---------------------------------------------------------------
    def formation(self, level: int) -> str:
        return f"{self.prefix}/formation/{level}"

    @property
    def mission(self) -> str:
        return f"{self.prefix}/mission"

    @property
    def plan(self) -> str:
        """Where the leader's planner says what it decided (docs/planning.md)."""
        return f"{self.prefix}/plan"

    @property
    def time(self) -> str:
        """Where every time server answers (docs/fleet-time.md)."""
        return f"{self.prefix}/time"

    def obstacle(self, obstacle_id: str) -> str:
        """One obstacle's key; `obstacle_id` is one key chunk (letters, digits, _ and -)."""
        if not obstacle_id or not all(c.isalnum() or c in "_-" for c in obstacle_id):
            raise ValueError(f"an obstacle id is letters, digits, _ and -, got {obstacle_id!r}")
        return f"{self.prefix}/obstacle/{obstacle_id}"

    def cell(self, label: Label, cx: int, cy: int) -> str:
        """Robot `label`'s pose copy in spatial cell (cx, cy), the square [cx·c, (cx+1)·c) × [cy·c, (cy+1)·c)."""
        return f"{self.prefix}/cell/{int(cx)}/{int(cy)}/{label.key()}"

    def tool(self, name: str) -> str:
        return f"{self.prefix}/tools/{name}"

    @property
    def recorder(self) -> str:
        """The token a `fleet record` holds while it records (`fleet launch` waits for it)."""
        return self.tool("record")

    # ----- wildcards ----------------------------------------------------------------------
    def every(self, kind: RobotKind) -> str:
        """Every robot's key of one family, e.g. `fleet/<name>/pose/**`."""
        return f"{self.prefix}/{kind}/**"

    @property
    def every_batch(self) -> str:
        return f"{self.prefix}/batch/**"

    @property
    def every_formation(self) -> str:
        return f"{self.prefix}/formation/*"

    @property
    def every_obstacle(self) -> str:
        return f"{self.prefix}/obstacle/*"

    def cells_of(self, label: Label) -> str:
        """Robot `label`'s pose copies in every spatial cell (what the router's access rules let it put)."""
        return f"{self.prefix}/cell/*/*/{label.key()}"

    def every_in_cell(self, cx: int, cy: int) -> str:
        """Every robot's pose copy in one spatial cell."""
        return f"{self.prefix}/cell/{int(cx)}/{int(cy)}/**"

    @property
    def every_cell(self) -> str:
        """Every pose copy of every cell."""
        return f"{self.prefix}/cell/**"

    @property
    def every_tool(self) -> str:
        return f"{self.prefix}/tools/**"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    # ----- parsing ------------------------------------------------------------------------
    def parse(self, key: str) -> ParsedKey | None:
        """What a key of this fleet names, or None for a key outside it or of no known shape."""
        parsed = parse_key(key)
        return parsed if parsed is not None and parsed.fleet == self.fleet_name else None

    def label_of(self, key: str) -> Label:
        """The robot a per-robot key of this fleet names; ValueError for any other key."""
        parsed = self.parse(key)
        if parsed is None or parsed.label is None:
            raise ValueError(f"not a per-robot key of fleet {self.fleet_name}: {key!r}")
        return parsed.label


def fleet_of(key: str) -> str | None:
    """The fleet a key is under (`fleet/<name>/...`), whether its family is known here or not
    (a newer sender's), or None for a key outside every fleet."""
    parts = key.split("/")
    return parts[1] if len(parts) >= 3 and parts[0] == "fleet" and parts[1] else None


def parse_key(key: str) -> ParsedKey | None:
    """What a key of any fleet names (`fleet/<name>/...`), or None if it is of no known shape."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != "fleet" or not parts[1]:
        return None
    fleet, kind, rest = parts[1], parts[2], parts[3:]
    if kind in ROBOT_KINDS or kind in PROCESS_KINDS:
        if len(rest) != 3:
            return None
        try:
            return ParsedKey(fleet, kind, label=Label.parse("/".join(rest)))
        except ValueError:
            return None
    if kind == "formation":
        if len(rest) != 1 or not rest[0].isdigit():
            return None
        return ParsedKey(fleet, kind, level=int(rest[0]))
    if kind in ("mission", "time", "plan"):
        return ParsedKey(fleet, kind) if not rest else None
    if kind == "obstacle":
        return ParsedKey(fleet, kind) if len(rest) == 1 and rest[0] else None
    if kind == "tools":
        return ParsedKey(fleet, kind) if len(rest) == 1 and rest[0] else None
    if kind == "cell":
        return _parse_cell(fleet, rest)
    return None


def _parse_cell(fleet: str, rest: list[str]) -> ParsedKey | None:
    """`cell/<cx>/<cy>/<level>/<i>/<j>`: two integers (signed) and a robot's label."""
    if len(rest) != 5 or not all(_is_int(chunk) for chunk in rest[:2]):
        return None
    try:
        label = Label.parse("/".join(rest[2:]))
    except ValueError:
        return None
    return ParsedKey(fleet, "cell", label=label, cell=(int(rest[0]), int(rest[1])))


def _is_int(chunk: str) -> bool:
    digits = chunk[1:] if chunk.startswith("-") else chunk
    return digits.isdigit() and digits.isascii()
