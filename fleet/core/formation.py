"""A whole formation: hierarchy, offsets and per-level timelines, and every robot's virtual leader.

This is the one place where T is composed over the hierarchy. A robot's agent takes one step
of it (`Formation.slot`, from its reference robot's virtual leader), the one-process simulator
and the preflight take all steps at once (`Formation.virtual_leaders`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from fleet.core.arrays import Array
from fleet.core.hierarchy import Hierarchy, LevelShape
from fleet.core.paths import LeaderState
from fleet.core.timeline import Timeline
from fleet.core.transform import TransformParams, derivatives
from fleet.core.virtual_leader import Kinematics, UnicyclePose, leader_frame, place, pose_of


@dataclass(frozen=True)
class Heading:
    """The heading a "leader"-frame level turns with (the fleet leader's) and its two rates."""

    theta_rad: float = 0.0
    omega_radps: float = 0.0
    domega_radps2: float = 0.0


@dataclass(frozen=True)
class LevelSpec:
    """One level: its shape, the offset h of child j = 1..children, and its initial transform.

    `frame`: "world" applies F in the world frame (the paper); "leader" turns the level's
    offsets with the fleet leader's heading, ξ = ξ_C + Q(θ₀)·F·h.
    `reference`: "virtual" builds on the reference robot's virtual leader (Section IV-A);
    "actual" on its measured position (Example 1's level-2 law), keeping the virtual leader's
    velocity and acceleration for the feedforward.
    """

    shape: LevelShape
    offsets_m: tuple[tuple[float, float], ...]
    transform: TransformParams
    frame: Literal["world", "leader"] = "world"
    reference: Literal["virtual", "actual"] = "virtual"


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
        self._references: NDArray[np.intp] = np.array(
            [r.reference if r.reference is not None else 0 for r in self.hierarchy.robots], dtype=np.intp
        )
        # Inside a level a child may hang under an earlier sibling (a tree), so each level is
        # placed in batches whose references are already placed.
        self._level_batches = [
            [
                _Batch.of(members, self._references[members], self.offsets_m[members])
                for members in _by_depth(
                    np.array([r.number for r in self.hierarchy.at_level(k)], dtype=np.intp), self._references
                )
            ]
            for k in range(1, len(self.levels) + 1)
        ]
        # F, Ḟ, F̈ change only while a command runs; between commands the last ones are reused.
        self._transform_cache: list[tuple[object, tuple[Array, Array, Array]] | None] = [None] * len(self.levels)

    def timeline(self, level: int) -> Timeline:
        if not 1 <= level <= len(self.levels):
            raise ValueError(f"level must be 1..{len(self.levels)} (got {level})")
        return self.timelines[level - 1]

    def level_of(self, number: int) -> LevelSpec:
        return self.levels[self.hierarchy.robots[number].label.level - 1]

    def transform_at(self, level: int, t_s: float, heading: Heading = Heading()) -> tuple[Array, Array, Array]:
        """F, Ḟ, F̈ of `level` at time t, in the world frame (turned with `heading` if the level asks).

        The arrays are read-only: they (and the tuple of them) are handed out again while the level's F
        stays the same.
        """
        state = self.timeline(level).at(t_s)
        turned = self.levels[level - 1].frame == "leader"
        key = (state, heading) if turned else state
        cached = self._transform_cache[level - 1]
        if cached is not None and cached[0] == key:
            return cached[1]
        f, f_dot, f_ddot = derivatives(state.value, state.rate, state.acceleration)
        if turned:
            f, f_dot, f_ddot = leader_frame(
                f, f_dot, f_ddot, heading.theta_rad, heading.omega_radps, heading.domega_radps2
            )
        for m in (f, f_dot, f_ddot):
            m.flags.writeable = False
        transforms = (f, f_dot, f_ddot)
        self._transform_cache[level - 1] = (key, transforms)
        return transforms

    def slot(
        self,
        number: int,
        reference: Kinematics,
        reference_theta_rad: float,
        t_s: float,
        heading: Heading = Heading(),
        actual_position_m: Array | None = None,
    ) -> tuple[Kinematics, UnicyclePose]:
        """Robot `number`'s virtual leader, one step of T from its reference robot's virtual leader.

        `actual_position_m` is the reference robot's measured position, used by levels whose
        `reference` is "actual"; without it (no measurement yet) the virtual one stands in.
        """
        spec = self.level_of(number)
        if spec.reference == "actual" and actual_position_m is not None:
            reference = Kinematics(
                np.asarray(actual_position_m, dtype=np.float64), reference.velocity_mps, reference.acceleration_mps2
            )
        f, f_dot, f_ddot = self.transform_at(self.hierarchy.robots[number].label.level, t_s, heading)
        point = place(reference, f, f_dot, f_ddot, self.offsets_m[number])
        return point, pose_of(point, reference_theta_rad)

    def virtual_leaders(
        self, leader: LeaderState, t_s: float, actual_positions_m: Array | None = None
    ) -> tuple[Kinematics, UnicyclePose]:
        """Every robot's virtual leader at time t (robot 0's is the leader's own reference).

        `actual_positions_m` (N, 2) are the robots' measured positions, for "actual" levels.
        """
        n = len(self.hierarchy)
        # One row per robot: position, velocity, acceleration (x, y each), so each batch of a
        # level is one gather, one product with the stacked F, Ḟ, F̈ and one scatter.
        state = np.empty((n, 6))
        state[0] = leader.kinematics_row()
        heading = Heading(leader.theta_rad, leader.omega_radps, leader.domega_radps2)
        for level, batches in enumerate(self._level_batches, start=1):
            stacked_t = np.concatenate(self.transform_at(level, t_s, heading)).T.copy()  # (2, 6): [F; Ḟ; F̈]ᵀ
            actual = self.levels[level - 1].reference == "actual" and actual_positions_m is not None
            for batch in batches:
                centre = np.take(state, batch.references, axis=0)
                if actual:
                    centre[:, 0:2] = np.take(actual_positions_m, batch.references, axis=0)  # type: ignore[arg-type]
                state[batch.rows] = centre + batch.offsets_m @ stacked_t
        points = Kinematics(state[:, 0:2], state[:, 2:4], state[:, 4:6])
        # Headings: the direction of motion; a slot at rest keeps its reference's heading,
        # handed down level by level (only then is the loop over batches needed again).
        poses = pose_of(points, leader.theta_rad)
        resting = poses.v_mps <= 0.0
        poses.theta_rad[0], poses.v_mps[0], poses.omega_radps[0] = leader.theta_rad, leader.v_mps, leader.omega_radps
        resting[0] = False
        if resting.any():
            theta = poses.theta_rad
            for batches in self._level_batches:
                for batch in batches:
                    still = batch.members[resting[batch.members]]
                    theta[still] = theta[self._references[still]]
        return points, poses


@dataclass(frozen=True)
class _Batch:
    """Robots of one level placed together: their numbers, their references' and their offsets.
    `rows` is a slice when the numbers run consecutively (breadth-first numbering makes a star
    level one run), which numpy writes many times faster than an index array."""

    members: NDArray[np.intp]
    references: NDArray[np.intp]
    offsets_m: Array
    rows: slice | NDArray[np.intp]

    @classmethod
    def of(cls, members: NDArray[np.intp], references: NDArray[np.intp], offsets_m: Array) -> _Batch:
        numbers = np.asarray(members, dtype=np.intp)
        consecutive = bool(np.all(np.diff(numbers) == 1))
        rows = slice(int(numbers[0]), int(numbers[-1]) + 1) if consecutive else numbers
        return cls(numbers, np.asarray(references, dtype=np.intp), np.ascontiguousarray(offsets_m), rows)


def _by_depth(members: NDArray[np.intp], references: NDArray[np.intp]) -> list[NDArray[np.intp]]:
    """Split one level's members into batches whose references lie outside the batch."""
    member_set = set(int(m) for m in members)
    depth: dict[int, int] = {}
    for m in members:  # breadth-first order: a reference inside the level comes first
        ref = int(references[m])
        depth[int(m)] = depth[ref] + 1 if ref in member_set else 0
    batches: dict[int, list[int]] = {}
    for m, d in depth.items():
        batches.setdefault(d, []).append(m)
    return [np.array(batches[d], dtype=np.intp) for d in sorted(batches)]
