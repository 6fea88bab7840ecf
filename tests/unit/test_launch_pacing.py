"""How `fleet launch` paces its agents' start: at most WAVE_PROCESSES starting at once, the next as
soon as any one holds its token, the leader last once every other robot is up."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from fleet.config import load_config
from fleet.core.hierarchy import LEADER, Label
from fleet.ops import launch

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "example1.toml"


class _Running:
    def __init__(self) -> None:
        self.code: int | None = None

    def poll(self) -> int | None:
        return self.code


@dataclass
class _Child:
    name: str
    process: _Running = field(default_factory=_Running)


@dataclass
class _Fleet:
    """A supervisor and a liveliness watcher in one: each look at the tokens brings up the robot of
    the oldest process still starting (`slow` names robots that never come up)."""

    slow: set[str] = field(default_factory=set)
    started: list[tuple[str, int, frozenset[str]]] = field(default_factory=list)
    """Each start: the robot, how many were starting at that moment, who was up."""
    up: set[str] = field(default_factory=set)
    pending: list[str] = field(default_factory=list)

    def start(self, name: str, args: list[str]) -> _Child:
        robot = args[args.index("--robot") + 1]
        self.started.append((robot, len(self.pending), frozenset(self.up)))
        self.pending.append(robot)
        return _Child(name)

    def alive(self) -> frozenset[Label]:
        ready = [robot for robot in self.pending if robot not in self.slow]
        if ready:
            self.pending.remove(ready[0])
            self.up.add(ready[0])
        return frozenset(Label.parse(robot) for robot in self.up)


def _run(fleet: _Fleet) -> None:
    config = load_config(CONFIG)
    launch._start_agents(config, str(CONFIG), fleet, fleet, threading.Event())  # type: ignore[arg-type]


def test_never_more_than_a_wave_starting_and_the_leader_last_once_all_are_up() -> None:
    fleet = _Fleet()
    _run(fleet)
    robots = [robot for robot, _, _ in fleet.started]
    assert sorted(robots) == sorted(str(label) for label in load_config(CONFIG).robot_labels())
    # The window fills, then each start follows the first token to appear (not the slowest of a batch).
    starting_at_each = [starting for _, starting, _ in fleet.started[:-1]]
    assert starting_at_each == [min(i, launch.WAVE_PROCESSES - 1) for i in range(len(robots) - 1)]
    leader, starting, up = fleet.started[-1]
    assert leader == str(LEADER) and starting == 0 and up == set(robots[:-1])


def test_one_slow_robot_holds_back_only_its_own_slot(monkeypatch: pytest.MonkeyPatch) -> None:
    """A process that never shows its token does not stop the others starting; after WAVE_WAIT_S
    it no longer holds back the leader either."""
    monkeypatch.setattr(launch, "WAVE_WAIT_S", 0.3)
    fleet = _Fleet(slow={"2/2/3"})  # the first one started
    _run(fleet)
    robots = [robot for robot, _, _ in fleet.started]
    assert robots[0] == "2/2/3" and robots[-1] == str(LEADER) and len(robots) == 9
    # The seven between them started while it was still starting, a slot short.
    assert all(starting <= launch.WAVE_PROCESSES - 1 for _, starting, _ in fleet.started)
    assert "2/2/3" not in fleet.started[-1][2]  # the leader started without it, after the wait
    assert all(starting <= launch.WAVE_PROCESSES - 1 for _, starting, _ in fleet.started)
