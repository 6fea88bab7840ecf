"""The formation's hierarchy: a directed hierarchical product of per-level trees, and its labels.

Level k replaces every robot of level k−1 by the root of a small tree of `children` robots
(a star by default; any tree rooted at that robot when `parents` is given). Robots are numbered
breadth-first: the leader is 0, then level 1, then level 2 grouped by their level-1 robot, and
so on. A robot of level k is labelled (k, i, j): i is the number of the level-(k−1) robot that
roots its group (its sub-leader), j its 1-based place in that group. For two levels of stars
this is the paper's (i, j); the leader is (0, 0, 0).

Inside a group, child j is placed relative to its tree parent `parents[j−1]` (0 means the
sub-leader itself, q > 0 means child q of the same group): that parent is its reference robot.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class LevelShape:
    """How one level hangs under the level above: group size and the tree inside each group."""

    children: int
    parents: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if self.children < 1:
            raise ValueError("children must be >= 1")
        if self.parents is not None:
            if len(self.parents) != self.children:
                raise ValueError(f"parents must list one parent per child ({self.children}), got {len(self.parents)}")
            for j, parent in enumerate(self.parents, start=1):
                if not 0 <= parent < j:
                    raise ValueError(
                        f"parents[{j - 1}] = {parent}: child {j}'s parent must be 0 (the sub-leader) "
                        f"or an earlier child 1..{j - 1}"
                    )

    def parent_in_group(self, j: int) -> int:
        return 0 if self.parents is None else self.parents[j - 1]


@dataclass(frozen=True)
class Label:
    """A robot's (level, i, j) label; also its key suffix `<level>/<i>/<j>`."""

    level: int
    i: int
    j: int

    def key(self) -> str:
        return f"{self.level}/{self.i}/{self.j}"

    def __str__(self) -> str:
        return self.key()

    @classmethod
    def parse(cls, text: str) -> Label:
        parts = text.strip().split("/")
        if len(parts) != 3 or not all(p.isdigit() for p in parts):
            raise ValueError(f"a robot is LEVEL/I/J with three non-negative integers, got {text!r}")
        return cls(int(parts[0]), int(parts[1]), int(parts[2]))


LEADER = Label(0, 0, 0)


@dataclass(frozen=True)
class Robot:
    """One node of the hierarchy."""

    number: int
    label: Label
    reference: int | None  # the robot whose virtual leader this one's is built on; None for the leader
    group_root: int | None  # the sub-leader that roots this robot's group (the label's i)


class Hierarchy:
    """All robots of a formation, with lookups by number and label."""

    def __init__(self, levels: Sequence[LevelShape]) -> None:
        if not levels:
            raise ValueError("a hierarchy needs at least one level")
        self.levels: tuple[LevelShape, ...] = tuple(levels)
        robots = [Robot(0, LEADER, None, None)]
        previous = [0]
        for level_number, shape in enumerate(self.levels, start=1):
            current: list[int] = []
            for root in previous:
                first = len(robots)
                for j in range(1, shape.children + 1):
                    q = shape.parent_in_group(j)
                    reference = root if q == 0 else first + q - 1
                    robots.append(Robot(len(robots), Label(level_number, root, j), reference, root))
                    current.append(len(robots) - 1)
            previous = current
        self.robots: tuple[Robot, ...] = tuple(robots)
        self._by_label = {robot.label: robot for robot in robots}

    def __len__(self) -> int:
        return len(self.robots)

    def by_label(self, label: Label) -> Robot:
        try:
            return self._by_label[label]
        except KeyError:
            raise KeyError(f"no robot {label} in this hierarchy") from None

    def parent(self, number: int) -> Robot | None:
        reference = self.robots[number].reference
        return None if reference is None else self.robots[reference]

    def children(self, number: int) -> list[Robot]:
        return [robot for robot in self.robots if robot.reference == number]

    def ancestors(self, number: int) -> list[Robot]:
        """Reference robots from the nearest up to the leader."""
        chain: list[Robot] = []
        parent = self.parent(number)
        while parent is not None:
            chain.append(parent)
            parent = self.parent(parent.number)
        return chain

    def at_level(self, level: int) -> list[Robot]:
        return [robot for robot in self.robots if robot.label.level == level]
