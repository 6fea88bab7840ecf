"""`fleet graph`: the hierarchy as a tree, with each robot's offset and keys."""

from __future__ import annotations

from fleet.config import FleetConfig
from fleet.contract.keys import Keys
from fleet.core.hierarchy import Hierarchy


def render_tree(config: FleetConfig) -> str:
    formation = config.formation()
    hierarchy: Hierarchy = config.hierarchy
    keys = Keys(config.fleet.name)
    lines = [
        f"fleet {config.fleet.name}: {len(hierarchy)} robots in {len(formation.levels)} levels "
        f"(keys under {keys.prefix}/<pose|reference|alive|status>/<level>/<i>/<j>)"
    ]

    def describe(number: int) -> str:
        robot = hierarchy.robots[number]
        if robot.reference is None:
            return f"{robot.label}  leader ({config.leader.path})  #{number}  {keys.pose(robot.label)}"
        spec = formation.level_of(number)
        hx, hy = formation.offsets_m[number]
        options = (
            "" if (spec.frame, spec.reference) == ("world", "virtual") else f" [{spec.frame} frame, {spec.reference}]"
        )
        slot = f"h=({hx:g}, {hy:g}) under F{robot.label.level}{options}"
        return f"{robot.label}  #{number}  {slot}  {keys.pose(robot.label)}"

    def walk(number: int, prefix: str) -> None:
        children = hierarchy.children(number)
        for k, child in enumerate(children):
            last = k == len(children) - 1
            lines.append(prefix + ("└── " if last else "├── ") + describe(child.number))
            walk(child.number, prefix + ("    " if last else "│   "))

    lines.append(describe(0))
    walk(0, "")
    return "\n".join(lines)
