"""The fleet as a scene, in pure data: robots, their desired slots, the hierarchy's links, errors.

`SceneState` keeps the newest pose and reference of every robot it is told about; `snapshot`
turns that into a `Scene` at one instant. Nothing here knows Foxglove, zenoh or a file, so the
recorder (on the sim's clock or the wall clock) and the live view build the same scene.
`fleet.observe.scene_foxglove` turns a `Scene` into Foxglove's well-known messages.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict

from fleet.contract.keys import parse_key
from fleet.contract.wire import FAST_FIELDS, OBSTACLE_KEEP_S, Obstacle, Plan, Pose, Reference
from fleet.core.hierarchy import Hierarchy, Label
from fleet.core.planner.world_map import WorldMap
from fleet.core.safety import neighbour_pairs

Colour = tuple[float, float, float, float]

# One colour a level (tab10's first colours), robots opaque, slots translucent.
_LEVEL_RGB: tuple[tuple[float, float, float], ...] = (
    (0.12, 0.47, 0.71),
    (1.00, 0.50, 0.05),
    (0.17, 0.63, 0.17),
    (0.84, 0.15, 0.16),
    (0.58, 0.40, 0.74),
    (0.55, 0.34, 0.29),
)
SLOT_ALPHA = 0.35
FORGET_AFTER_S = 2.0


class Placed(NamedTuple):
    """What a scene takes of a pose or a reference: when, and where it puts the robot (or its slot)."""

    t: float
    x: float
    y: float
    theta: float


_PLACED_COLUMNS = {
    model: [[name for name, _ in FAST_FIELDS[model]].index(name) for name in Placed._fields]
    for model in (Pose, Reference)
}
"""Where a Placed's values stand in a pose's (a reference's) values, FAST_FIELDS order."""


def level_colour(level: int, alpha: float = 1.0) -> Colour:
    r, g, b = _LEVEL_RGB[level % len(_LEVEL_RGB)]
    return (r, g, b, alpha)


def hierarchy_links(hierarchy: Hierarchy) -> list[tuple[Label, Label]]:
    """(parent, child) for every robot with a reference robot, in the hierarchy's numbering."""
    links = []
    for robot in hierarchy.robots:
        parent = hierarchy.parent(robot.number)
        if parent is not None:
            links.append((parent.label, robot.label))
    return links


@dataclass(frozen=True)
class Mark:
    """A robot's measured pose, or its slot (desired pose), at one instant."""

    label: Label
    x_m: float
    y_m: float
    theta_rad: float

    @property
    def level(self) -> int:
        return self.label.level


@dataclass(frozen=True)
class Link:
    """A line of the hierarchy from a robot's reference robot to the robot itself."""

    parent: Label
    child: Label
    start_m: tuple[float, float]
    end_m: tuple[float, float]


@dataclass(frozen=True)
class Scene:
    """Everything drawn at instant `t_s`: only robots heard from appear."""

    t_s: float
    robots: tuple[Mark, ...]
    slots: tuple[Mark, ...]
    links: tuple[Link, ...]
    error_m: dict[Label, float]
    obstacles: tuple[tuple[float, float, float], ...] = ()
    """x_m, y_m, radius_m of every obstacle heard within `OBSTACLE_KEEP_S` of the newest pose."""
    separation_m: float = 0.0
    """Drawn as a disc of this diameter round each robot (discs touching: robots at the separation); 0: none."""
    polygons: tuple[tuple[tuple[float, float], ...], ...] = ()
    """The corners of every polygon obstacle: the config's map and those heard."""
    planned: tuple[tuple[float, float], ...] = ()
    """Where the planner's latest transition puts the slots when it ends (empty when nothing is planned)."""

    def worst_error_by_level_m(self) -> dict[int, float]:
        worst: dict[int, float] = {}
        for label, error in self.error_m.items():
            worst[label.level] = max(error, worst.get(label.level, 0.0))
        return worst


class FormationError(BaseModel):
    """Recorded and served on `/formation_error`: distance of robots from their slots.

    `levels_m[k]` is the worst robot of level k+1 (the leader, level 0, is left out: its slot is
    the path itself); NaN-free, a level with no robot heard yet is 0.
    """

    model_config = ConfigDict(frozen=True)

    t: float
    worst_m: float
    mean_m: float
    levels_m: list[float]


class SafetySummary(BaseModel):
    """Recorded on `/safety`: the closest two robots (centres) and the closest robot to an obstacle's edge.

    None when fewer than two robots (or no obstacle) are in the scene.
    """

    model_config = ConfigDict(frozen=True)

    t: float
    closest_m: float | None
    first: str
    second: str
    obstacle_m: float | None
    obstacle_robot: str


def safety_summary(scene: Scene) -> SafetySummary:
    """The scene's closest pair of robots and closest approach to an obstacle (of equals, the first
    pair in the scene's order). Grid cells as wide as an upper bound of the closest distance (the
    nearest neighbours in x and in y order) hold few robots each: linear in the fleet, not N²."""
    robots = scene.robots
    xy = np.array([(mark.x_m, mark.y_m) for mark in robots], dtype=np.float64).reshape(-1, 2)
    best, pair = _closest_pair(xy)
    edge, near = math.inf, ""
    for x, y, radius in scene.obstacles:
        if len(xy):
            gaps = np.hypot(xy[:, 0] - x, xy[:, 1] - y) - radius
            k = int(np.argmin(gaps))
            if gaps[k] < edge:
                edge, near = float(gaps[k]), str(robots[k].label)
    first, second = (str(robots[pair[0]].label), str(robots[pair[1]].label)) if pair else ("", "")
    return SafetySummary(
        t=scene.t_s,
        closest_m=best if math.isfinite(best) else None,
        first=first,
        second=second,
        obstacle_m=edge if math.isfinite(edge) else None,
        obstacle_robot=near,
    )


def _closest_pair(xy: NDArray[np.float64]) -> tuple[float, tuple[int, int] | None]:
    """The smallest distance between two rows of `xy` and the first such pair (i < k) in row order."""
    if len(xy) < 2:
        return math.inf, None
    bound = math.inf
    for axis in (0, 1):
        ordered = xy[np.argsort(xy[:, axis], kind="stable")]
        bound = min(bound, float(np.min(np.hypot(*(ordered[1:] - ordered[:-1]).T))))
    if bound == 0.0:  # two robots at one point: the grid needs a width; any pair at 0 is closest
        bound = 1e-9
    i, k = neighbour_pairs(xy, bound * (1.0 + 1e-9))
    ahead = i < k
    i, k = i[ahead], k[ahead]  # sorted by (i, k): argmin takes the first of equals
    if len(i) == 0:
        return math.inf, None
    gaps = np.hypot(xy[i, 0] - xy[k, 0], xy[i, 1] - xy[k, 1])
    m = int(np.argmin(gaps))
    return float(gaps[m]), (int(i[m]), int(k[m]))


def formation_error(scene: Scene, levels: int) -> FormationError:
    """The scene's error summary for a hierarchy of `levels` levels below the leader."""
    followers = [e for label, e in scene.error_m.items() if label.level > 0]
    by_level = scene.worst_error_by_level_m()
    return FormationError(
        t=scene.t_s,
        worst_m=max(followers, default=0.0),
        mean_m=sum(followers) / len(followers) if followers else 0.0,
        levels_m=[by_level.get(level, 0.0) for level in range(1, levels + 1)],
    )


@dataclass
class SceneState:
    """The newest pose and reference of every robot of one hierarchy."""

    hierarchy: Hierarchy
    poses: dict[Label, Pose | Placed] = field(default_factory=dict)
    references: dict[Label, Reference | Placed] = field(default_factory=dict)
    obstacles: dict[str, Obstacle] = field(default_factory=dict)
    separation_m: float = 0.0
    """The safety layer's min_separation_m when it is on (separation discs), else 0."""
    world: WorldMap = field(default_factory=WorldMap)
    """The config's map, drawn with the obstacles heard."""
    plan: Plan | None = None

    def __post_init__(self) -> None:
        self._links = hierarchy_links(self.hierarchy)
        self._labels = {robot.label for robot in self.hierarchy.robots}
        self._keys: dict[str, tuple[str, Label | None]] = {}

    @property
    def levels(self) -> int:
        return len(self.hierarchy.levels)

    def observe(self, key: str, message: object) -> bool:
        """Take a pose or reference published on `key` (`fleet/<name>/<kind>/L/I/J`), or an obstacle
        (`fleet/<name>/obstacle/<id>`); True if used."""
        if isinstance(message, Obstacle):
            parsed = parse_key(key)
            if parsed is None or parsed.kind != "obstacle":
                return False
            self.obstacles[key] = message
            return True
        if isinstance(message, Plan):
            if message.commands or message.state in ("clear", "returning"):
                self.plan = message
            return True
        if key not in self._keys:
            self._keys[key] = _kind_and_label(key, self._labels)
        kind, label = self._keys[key]
        if label is None:
            return False
        if kind == "pose" and isinstance(message, Pose):
            self.poses[label] = message
            return True
        if kind == "reference" and isinstance(message, Reference):
            self.references[label] = message
            return True
        return False

    def observe_rows(
        self, model: type[Pose] | type[Reference], keys: Sequence[str], values: NDArray[np.float64]
    ) -> int:
        """Take many poses (or references) at once, as `observe` takes each: per key its row of `values` (the
        model's fields, FAST_FIELDS order), kept as a `Placed`; returns how many were used. A process's batch
        is hundreds: a model built for each was most of a live view's frame."""
        kind = "pose" if model is Pose else "reference"
        kept: dict[Label, Any] = self.poses if model is Pose else self.references
        known, labels = self._keys, self._labels
        used = 0
        for key, row in zip(keys, values[:, _PLACED_COLUMNS[model]].tolist(), strict=True):
            found = known.get(key)
            if found is None:
                found = known[key] = _kind_and_label(key, labels)
            if found[1] is not None and found[0] == kind:
                kept[found[1]] = Placed._make(row)
                used += 1
        return used

    def snapshot(self, t_s: float, forget_after_s: float | None = FORGET_AFTER_S) -> Scene:
        """The scene at `t_s`; a robot whose last pose (or slot) is `forget_after_s` older than the
        newest one heard has gone and is left out (relative to the newest, so replays work too)."""
        poses, references = self.poses, self.references
        if forget_after_s is not None and poses:
            newest = max(p.t for p in poses.values())
            poses = {label: p for label, p in poses.items() if newest - p.t <= forget_after_s}
            references = {label: r for label, r in references.items() if newest - r.t <= forget_after_s}
        newest_s = max((p.t for p in poses.values()), default=t_s)
        heard = [o for o in self.obstacles.values() if abs(newest_s - o.t) <= OBSTACLE_KEEP_S]
        obstacles = tuple((o.x, o.y, o.radius_m) for o in heard if o.points is None) + tuple(
            (float(x), float(y), float(r)) for x, y, r in self.world.discs_xyr_m
        )
        polygons = tuple(tuple((p[0], p[1]) for p in o.points) for o in heard if o.points) + tuple(
            tuple((float(x), float(y)) for x, y in polygon.exterior.coords[:-1]) for polygon in self.world.polygons
        )
        plan = self.plan
        planned = tuple((p[0], p[1]) for p in plan.slots_ahead) if plan is not None and plan.commands else ()
        robots = tuple(Mark(label, p.x, p.y, p.theta) for label, p in poses.items())
        slots = tuple(Mark(label, r.x, r.y, r.theta) for label, r in references.items())
        links = []
        for parent, child in self._links:
            if parent in poses and child in poses:
                a, b = poses[parent], poses[child]
                links.append(Link(parent, child, (a.x, a.y), (b.x, b.y)))
        error = {
            label: math.hypot(pose.x - references[label].x, pose.y - references[label].y)
            for label, pose in poses.items()
            if label in references
        }
        order = _by_label
        return Scene(
            t_s,
            tuple(sorted(robots, key=order)),
            tuple(sorted(slots, key=order)),
            tuple(links),
            error,
            obstacles,
            self.separation_m,
            polygons,
            planned,
        )


def _kind_and_label(key: str, labels: set[Label]) -> tuple[str, Label | None]:
    """("pose" or "reference", the robot) of a key, or a None label for any other key."""
    parsed = parse_key(key)
    if parsed is None or parsed.kind not in ("pose", "reference") or parsed.label is None:
        return ("", None)
    return (parsed.kind, parsed.label if parsed.label in labels else None)


def _by_label(mark: Mark) -> tuple[int, int, int]:
    return (mark.label.level, mark.label.i, mark.label.j)
