"""A whole formation: hierarchy, offsets and per-level timelines, and every robot's virtual leader.

This is the one place where T is composed over the hierarchy. A robot's agent takes one step
of it (`Formation.slot`, from its reference robot's virtual leader), the one-process simulator
and the preflight take all steps at once (`Formation.virtual_leaders`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fleet.formation.hierarchy import Hierarchy, LevelShape
from fleet.formation.paths import LeaderState
from fleet.formation.timeline import Timeline
from fleet.formation.transform import TransformParams, derivatives
from fleet.formation.virtual_leader import Kinematics, UnicyclePose, place, pose_of

Array = NDArray[np.float64]


@dataclass(frozen=True)
class LevelSpec:
    """One level: its shape, the offset h of child j = 1..children, and its initial transform."""

    shape: LevelShape
    offsets_m: tuple[tuple[float, float], ...]
    transform: TransformParams


class Formation:
    """The pure description of a hierarchical formation; holds no clock and does no I/O."""

    def __init__(self, levels: Sequence[LevelSpec]) -> None:
        self.levels = tuple(levels)
        self.hierarchy = Hierarchy([level.shape for level in self.levels])
        self.timelines = [Timeline(level.transform) for level in self.levels]
        offsets = np.zeros((len(self.hierarchy), 2))
        for robot in self.hierarchy.robots[1:]:
            offsets[robot.number] = self.levels[robot.label.level - 1].offsets_m[robot.label.j - 1]
        self.offsets_m: Array = offsets
        self._references = np.array([r.reference if r.reference is not None else 0 for r in self.hierarchy.robots])
        # Inside a level a child may hang under an earlier sibling (a tree), so each level is
        # placed in batches whose references are already placed.
        self._level_batches = [
            _by_depth(np.array([r.number for r in self.hierarchy.at_level(k)]), self._references)
            for k in range(1, len(self.levels) + 1)
        ]

    def timeline(self, level: int) -> Timeline:
        if not 1 <= level <= len(self.levels):
            raise ValueError(f"level must be 1..{len(self.levels)} (got {level})")
        return self.timelines[level - 1]

    def transform_at(self, level: int, t_s: float) -> tuple[Array, Array, Array]:
        """F, Ḟ, F̈ of `level` at time t."""
        state = self.timeline(level).at(t_s)
        return derivatives(state.value, state.rate, state.acceleration)

    def slot(
        self, number: int, reference: Kinematics, reference_theta_rad: float, t_s: float
    ) -> tuple[Kinematics, UnicyclePose]:
        """Robot `number`'s virtual leader, one step of T from its reference robot's virtual leader."""
        level = self.hierarchy.robots[number].label.level
        f, f_dot, f_ddot = self.transform_at(level, t_s)
        point = place(reference, f, f_dot, f_ddot, self.offsets_m[number])
        return point, pose_of(point, reference_theta_rad)

    def virtual_leaders(self, leader: LeaderState, t_s: float) -> tuple[Kinematics, UnicyclePose]:
        """Every robot's virtual leader at time t (robot 0's is the leader's own reference)."""
        n = len(self.hierarchy)
        position = np.zeros((n, 2))
        velocity = np.zeros((n, 2))
        acceleration = np.zeros((n, 2))
        theta = np.zeros(n)
        root = leader.kinematics()
        position[0], velocity[0], acceleration[0] = root.position_m, root.velocity_mps, root.acceleration_mps2
        theta[0] = leader.theta_rad
        references = self._references
        for level, batches in enumerate(self._level_batches, start=1):
            f, f_dot, f_ddot = self.transform_at(level, t_s)
            for depth_members in batches:
                refs = references[depth_members]
                centre = Kinematics(position[refs], velocity[refs], acceleration[refs])
                point = place(centre, f, f_dot, f_ddot, self.offsets_m[depth_members])
                pose = pose_of(point, theta[refs])
                position[depth_members] = point.position_m
                velocity[depth_members] = point.velocity_mps
                acceleration[depth_members] = point.acceleration_mps2
                theta[depth_members] = pose.theta_rad
        points = Kinematics(position, velocity, acceleration)
        poses = pose_of(points, theta)
        poses = UnicyclePose(
            poses.x_m,
            poses.y_m,
            poses.theta_rad,
            np.where(np.arange(n) == 0, leader.v_mps, poses.v_mps),
            np.where(np.arange(n) == 0, leader.omega_radps, poses.omega_radps),
        )
        return points, poses


def _by_depth(members: Array, references: Array) -> list[Array]:
    """Split one level's members into batches whose references lie outside the batch."""
    member_set = set(int(m) for m in members)
    depth: dict[int, int] = {}
    for m in members:  # breadth-first order: a reference inside the level comes first
        ref = int(references[m])
        depth[int(m)] = depth[ref] + 1 if ref in member_set else 0
    batches: dict[int, list[int]] = {}
    for m, d in depth.items():
        batches.setdefault(d, []).append(m)
    return [np.array(batches[d]) for d in sorted(batches)]
