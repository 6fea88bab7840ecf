"""What a recorder knows of what it got and what it missed, for the recording's metadata and its exit line.

Per key: messages received, written, left out by a rate limit (`--rate-hz`), and refused (not
the wire's payloads); a process's batch (`batch/...`) counts as a batch, and each payload in it
under its robot's own key. Per robot, from its statuses: a status carries `periods`, the control periods
the robot has stepped, and a robot puts one pose each period it steps, before that period's status;
so the poses that arrived between two of its statuses, against the difference of their `periods`,
say how many of its poses never reached the recorder (zenoh drops nothing a subscriber can see: a
message the router could not pass on in time is dropped on the way, and shows only here). Counting
in order of arrival, the figure is exact up to a pose or two at each end where a status overtook one.
The same statuses give the robots' own missed periods (`missed_periods`) while the recorder ran.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field

from fleet.core.hierarchy import Label

COUNTS = ("received", "written", "rate_limited", "refused")
METADATA_NAME = "fleet-recording"
"""The MCAP metadata record the counts go in (written when the recording is finished)."""


@dataclass
class RobotTally:
    """One robot's poses counted in order of arrival, and its first and last status's counters."""

    poses: int = 0
    statuses: int = 0
    first: tuple[int, int, int] | None = None
    """(periods, missed_periods, poses counted) when its first status arrived."""
    last: tuple[int, int, int] | None = None

    def expected_poses(self) -> int:
        """Poses the robot put between its first and last status heard (its periods stepped)."""
        if self.first is None or self.last is None:
            return 0
        return max(0, self.last[0] - self.first[0])

    def arrived_poses(self) -> int:
        if self.first is None or self.last is None:
            return 0
        return self.last[2] - self.first[2]

    def missed_poses(self) -> int:
        return max(0, self.expected_poses() - self.arrived_poses())

    def missed_periods(self) -> int:
        """Periods the robot itself skipped while the recorder heard it."""
        if self.first is None or self.last is None:
            return 0
        return max(0, self.last[1] - self.first[1])

    def stepped_periods(self) -> int:
        return self.expected_poses()


@dataclass
class Ledger:
    """Counters of one recording; not thread-safe (the recorder's writing thread owns it)."""

    received: Counter[str] = field(default_factory=Counter)
    written: Counter[str] = field(default_factory=Counter)
    rate_limited: Counter[str] = field(default_factory=Counter)
    refused: Counter[str] = field(default_factory=Counter)
    robots: dict[Label, RobotTally] = field(default_factory=dict)
    batches: Counter[str] = field(default_factory=Counter)
    """Per process's batch key, the batches received (their payloads are counted under each robot's key)."""
    backlog_max: int = 0
    """The most messages waiting to be written at one time (the recorder falling behind, then catching up)."""
    overflowed: int = 0
    """Messages the recorder itself dropped: on arrival with too much waiting (`record_intake.MAX_BACKLOG_BYTES`),
    or still waiting when it had to finish the file."""

    def pose(self, label: Label) -> None:
        self.tally(label).poses += 1

    def tally(self, label: Label) -> RobotTally:
        """Robot `label`'s tally (a recorder keeps it by key: a label's hash is a dataclass's, in Python)."""
        tally = self.robots.get(label)
        if tally is None:
            tally = self.robots[label] = RobotTally()
        return tally

    def status(self, label: Label, periods: int, missed_periods: int) -> None:
        tally = self.robots.setdefault(label, RobotTally())
        tally.statuses += 1
        mark = (periods, missed_periods, tally.poses)
        if tally.first is None or periods < tally.first[0]:  # the first, or a robot restarted: count afresh
            tally.first = mark
        tally.last = mark

    def totals(self) -> dict[str, int]:
        tallies = self.robots.values()
        return {
            "received": sum(self.received.values()),
            "written": sum(self.written.values()),
            "rate_limited": sum(self.rate_limited.values()),
            "refused": sum(self.refused.values()),
            "poses_expected": sum(t.expected_poses() for t in tallies),
            "poses_arrived": sum(t.arrived_poses() for t in tallies),
            "poses_missed": sum(t.missed_poses() for t in tallies),
            "robot_periods_stepped": sum(t.stepped_periods() for t in tallies),
            "robot_periods_missed": sum(t.missed_periods() for t in tallies),
            "robots_counted": sum(1 for t in tallies if t.statuses >= 2),
            "batches": sum(self.batches.values()),
            "backlog_max": self.backlog_max,
            "overflowed": self.overflowed,
        }

    def by_family(self) -> dict[str, dict[str, int]]:
        """Received, written, rate-limited and refused per family (`pose`, `/scene`, ...)."""
        families: dict[str, dict[str, int]] = {}
        for name, counter in (
            ("received", self.received),
            ("written", self.written),
            ("rate_limited", self.rate_limited),
            ("refused", self.refused),
        ):
            for topic, count in counter.items():
                row = families.setdefault(_family(topic), dict.fromkeys(COUNTS, 0))
                row[name] += count
        return families

    def metadata(self, options: dict[str, object], started_s: float, ended_s: float) -> dict[str, str]:
        """The `fleet-recording` metadata record: every value a JSON text (MCAP metadata is str -> str)."""
        channels = {
            topic: [self.received[topic], self.written[topic]]
            for topic in sorted(set(self.received) | set(self.written))
        }
        missed = {
            str(label): {
                "poses_expected": t.expected_poses(),
                "poses_missed": t.missed_poses(),
                "periods_missed": t.missed_periods(),
            }
            for label, t in sorted(self.robots.items(), key=lambda item: (item[0].level, item[0].i, item[0].j))
            if t.missed_poses() or t.missed_periods()
        }
        return {
            "started_s": f"{started_s:.6f}",
            "ended_s": f"{ended_s:.6f}",
            "options": json.dumps(options),
            "totals": json.dumps(self.totals()),
            "families": json.dumps(self.by_family()),
            "channels": json.dumps(channels),
            "batches": json.dumps(dict(sorted(self.batches.items()))),
            "robots_missing": json.dumps(missed),
            "zenoh_drops": "not visible to a subscriber: a pose dropped on the way shows in poses_missed",
        }

    def summary(self) -> str:
        """One line for the log on exit."""
        t = self.totals()
        share = 100.0 * t["poses_arrived"] / t["poses_expected"] if t["poses_expected"] else 100.0
        return (
            f"received {t['received']}, wrote {t['written']} ({t['rate_limited']} left out by --rate-hz, "
            f"{t['refused']} refused, {t['overflowed']} dropped behind); "
            f"poses {t['poses_arrived']} of {t['poses_expected']} the robots put "
            f"({share:.2f} %, {t['poses_missed']} missed); the robots missed {t['robot_periods_missed']} of "
            f"{t['robot_periods_stepped'] + t['robot_periods_missed']} periods meanwhile"
        )


def _family(topic: str) -> str:
    """`fleet/<name>/pose/1/0/2` -> `pose`; a Foxglove topic (`/scene`) is its own family."""
    if topic.startswith("/"):
        return topic
    parts = topic.split("/")
    return parts[2] if len(parts) > 2 else topic
