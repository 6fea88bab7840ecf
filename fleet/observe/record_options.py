"""What `fleet record` is asked to keep: every key of the fleet, or only some robots or levels, and
some families at a lower rate (`--robots`, `--levels`, `--rate-hz KIND=HZ`).

The filters become the key expressions subscribed to, so a robot left out is never sent to the
recorder at all (the router does the filtering). A rate limit is applied on arrival, per key, on
the message's own time where it has one: a key of a limited family is written at most once per
1/HZ of its time, due instants kept on a grid so the rate written is the rate asked for, not a
submultiple of the robots' rate. Everything chosen is stated in the recording's metadata.

Spatial cell copies of poses (`cell/...`, safety on) are never recorded: they are the `pose/...`
payloads again. The subscriptions cover every key of one to three chunks below `fleet/<name>/`,
every per-robot family but poses and references, and the processes' batches, which carry those:
every family of the wire but the cells (six chunks).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from fleet.contract.keys import BATCHED_KINDS, ROBOT_KINDS, Keys, parse_key
from fleet.core.hierarchy import Label

RATE_KINDS: tuple[str, ...] = (*(kind for kind in ROBOT_KINDS if kind != "alive"), "scene")
"""Families a rate may be set for: the per-robot ones that carry messages, and the recorder's own
scene (`/scene`, `/tf`, `/formation_error`, `/safety`)."""


class OptionError(ValueError):
    """A recorder option that cannot be carried out; its text names the option."""


@dataclass(frozen=True)
class RecordOptions:
    """Which robots and families a recording keeps, and at what rate."""

    rate_hz: dict[str, float] = field(default_factory=dict)
    """Per family (RATE_KINDS): at most this many messages a second on each of its keys."""
    robots: tuple[Label, ...] | None = None
    """Only these robots' keys (None: every robot's)."""
    levels: tuple[int, ...] | None = None
    """Only robots of these levels (None: every level's)."""

    def admits(self, label: Label) -> bool:
        """Whether robot `label`'s keys are recorded."""
        if self.levels is not None and label.level not in self.levels:
            return False
        return self.robots is None or label in self.robots

    @property
    def whole(self) -> bool:
        """Every key at the rate it comes."""
        return not self.rate_hz and self.robots is None and self.levels is None

    def key_expressions(self, keys: Keys, groups: Sequence[Sequence[Label]] = ()) -> list[str]:
        """What to subscribe to: the fleet-wide keys; the admitted robots' keys of every family but the
        batched ones (poses and references); and the batches of the processes (`groups`) that run an
        admitted robot, which carry those. (Subscribed to on their own keys, poses and references would
        make every robot put its reference for the recorder, and the router pass on two samples a robot
        a period: `watch_batch.py`.)"""
        prefix = keys.prefix
        wide = [f"{prefix}/*", f"{prefix}/*/*", f"{prefix}/*/*/*"]
        kinds = [kind for kind in ROBOT_KINDS if kind not in BATCHED_KINDS]
        if self.robots is None and self.levels is None:
            return [*wide, *(f"{prefix}/{kind}/*/*/*" for kind in kinds), keys.every_batch]
        if self.robots is not None:
            own = [f"{prefix}/{kind}/{label.key()}" for label in self.robots if self.admits(label) for kind in kinds]
        else:
            own = [f"{prefix}/{kind}/{level}/*/*" for level in self.levels or () for kind in kinds]
        batches = [keys.batch(group[0]) for group in groups if any(self.admits(label) for label in group)]
        return [*wide, *own, *batches]

    def describe(self) -> dict[str, object]:
        """What the metadata says was chosen."""
        return {
            "whole": self.whole,
            "rate_hz": dict(self.rate_hz),
            "robots": None if self.robots is None else [str(label) for label in self.robots],
            "levels": None if self.levels is None else list(self.levels),
        }


def parse_rate_hz(items: Iterable[str]) -> dict[str, float]:
    """`KIND=HZ` items (repeatable, or comma-separated) into rates; OptionError names what is wrong."""
    rates: dict[str, float] = {}
    for item in (part.strip() for text in items for part in text.split(",")):
        if not item:
            continue
        kind, sep, value = item.partition("=")
        kind = kind.strip()
        if not sep:
            raise OptionError(f"--rate-hz: {item!r} is not KIND=HZ (e.g. pose=10)")
        if kind not in RATE_KINDS:
            raise OptionError(f"--rate-hz: no family {kind!r} (one of {', '.join(RATE_KINDS)})")
        try:
            hz = float(value)
        except ValueError:
            raise OptionError(f"--rate-hz: {kind}={value!r} is not a number") from None
        if not 0.0 < hz < float("inf"):
            raise OptionError(f"--rate-hz: {kind} must be > 0 Hz (got {value.strip()})")
        rates[kind] = hz
    return rates


def parse_robots(text: str, labels: list[Label]) -> tuple[Label, ...]:
    """`L/I/J,...` (a `*` in any place matches every value) into the fleet's robots it names."""
    chosen: list[Label] = []
    for pattern in (part.strip() for part in text.split(",")):
        if not pattern:
            continue
        parts = pattern.split("/")
        if len(parts) != 3 or not all(p == "*" or p.isdigit() for p in parts):
            raise OptionError(f"--robots: {pattern!r} is not LEVEL/I/J (digits or *)")
        matched = [label for label in labels if _matches(parts, label)]
        if not matched:
            raise OptionError(f"--robots: no robot {pattern} in the fleet")
        chosen += [label for label in matched if label not in chosen]
    if not chosen:
        raise OptionError("--robots: names no robot")
    return tuple(chosen)


def parse_levels(text: str, levels: int) -> tuple[int, ...]:
    """`0,2` into levels of a hierarchy of `levels` levels below the leader (0 is the leader's)."""
    chosen: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        if not part.isdigit() or int(part) > levels:
            raise OptionError(f"--levels: {part!r} is not a level of the fleet (0..{levels})")
        if int(part) not in chosen:
            chosen.append(int(part))
    if not chosen:
        raise OptionError("--levels: names no level")
    return tuple(chosen)


def _matches(parts: list[str], label: Label) -> bool:
    return all(p == "*" or int(p) == v for p, v in zip(parts, (label.level, label.i, label.j), strict=True))


class RateGate:
    """Per key, whether a message at time `t_s` of a rate-limited family is due (RecordOptions)."""

    def __init__(self, rate_hz: dict[str, float]) -> None:
        self._period_s = {kind: 1.0 / hz for kind, hz in rate_hz.items()}
        self._due_s: dict[str, float] = {}

    def period_s(self, kind: str) -> float | None:
        return self._period_s.get(kind)

    def due(self, key: str, period_s: float, t_s: float) -> bool:
        """True (and the next due instant moves on by one period) if `t_s` reached the key's due instant."""
        due = self._due_s.get(key)
        if due is not None and t_s < due - 1e-3 * period_s:
            return False
        # on the grid while messages keep up; restarted from t_s after a gap longer than a period
        self._due_s[key] = due + period_s if due is not None and t_s - due < period_s else t_s + period_s
        return True


def kind_of(key: str) -> str:
    """The family of a fleet key (`pose`, `status`, ...), or "" for one of no known shape."""
    parsed = parse_key(key)
    return parsed.kind if parsed is not None else ""
