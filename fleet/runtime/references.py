"""Where a follower's virtual leader comes from: its nearest living ancestor's published one.

Virtual leaders compose, so a robot can build its own from any ancestor's by applying T once
per level on the way down (the offsets and transforms of every level are in the config and the
formation book). Normally that ancestor is the reference robot itself; when it dies (its
liveliness token goes) or freezes (its reference goes stale), the next one up stands in, and
when it returns it takes its place again. Without any fresh ancestor the robot has no
reference and must stop.

No zenoh here: the agent feeds in what it hears and asks for the reference at its tick.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, cast

import numpy as np

from fleet.contract.bridge import MeasuredPose
from fleet.contract.wire import Pose, ReferenceLike
from fleet.core.formation import Formation, Heading
from fleet.core.virtual_leader import (
    Kinematics,
    Matrix,
    Point,
    UnicyclePose,
    kinematics_of_point,
    place_one,
    pose_of_one,
    unicycle_pose_of,
)

FUTURE_TOLERANCE_S = 1.0
HANDOVER_S = 0.3
"""A departed ancestor's last reference still serves this long after it was stamped, while no living
ancestor's is fresh and a living one above it may stand in: that one may be heard only once the
departure is seen (`FleetLink.watch_parent`), and its first reference takes a period or two to come.
With nobody above to stand in (the leader departed) the robot stops at once, as ever."""


def kinematics_of(reference: ReferenceLike) -> Kinematics:
    return Kinematics(
        np.array([reference.x, reference.y]),
        np.array([reference.vx, reference.vy]),
        np.array([reference.ax, reference.ay]),
    )


def heading_of(reference: ReferenceLike, dt_s: float) -> Heading:
    """The fleet leader's heading carried by a reference message, extrapolated by dt."""
    return Heading(
        reference.leader_theta + reference.leader_omega * dt_s + 0.5 * reference.leader_domega * dt_s * dt_s,
        reference.leader_omega + reference.leader_domega * dt_s,
        reference.leader_domega,
    )


@dataclass(slots=True)
class Chosen:
    """A robot's virtual leader for one period: the point T is applied to, the unicycle pose
    tracked, and the fleet leader's heading (for "leader"-frame levels below).

    Given in plain floats (`floats`), the point and pose arrays are built only when read: an agent
    in its own process steers and publishes from the floats, and eight small numpy arrays a period
    are a cost that shows (each period runs on caches other processes have emptied)."""

    _point: Kinematics | None
    _pose: UnicyclePose | None
    heading: Heading
    source: int | None = None  # the ancestor whose reference was used (None: the leader's own)
    age_s: float = 0.0  # how old that reference was
    paused: bool = False  # the leader's path, held still while its fleet is out of sight
    blocked: str = ""  # the leader, held short of what no formation shape can pass: why (docs/planning.md)
    floats: tuple[float, ...] | None = None
    """The same virtual leader in plain floats (x, y, vx, vy, ax, ay, θ, v, ω) when the chooser has them."""

    def __post_init__(self) -> None:
        if self.floats is None and (self._point is None or self._pose is None):
            raise ValueError("a Chosen needs its point and pose, or its floats")

    @property
    def point(self) -> Kinematics:
        point = self._point
        if point is None:
            f = cast(tuple[float, ...], self.floats)  # given when the arrays are not (__post_init__)
            point = kinematics_of_point((f[0], f[1], f[2], f[3], f[4], f[5]))
            self._point = point
        return point

    @property
    def pose(self) -> UnicyclePose:
        pose = self._pose
        if pose is None:
            f = cast(tuple[float, ...], self.floats)
            pose = unicycle_pose_of((f[0], f[1], f[6], f[7], f[8]))
            self._pose = pose
        return pose

    def reference_values(self, t_s: float) -> tuple[float, ...]:
        """The Reference at `t_s` of this virtual leader as `encode_fields` takes it (plain floats)."""
        h = self.heading
        heading = (float(h.theta_rad), float(h.omega_radps), float(h.domega_radps2))
        if self.floats is not None:
            return (t_s, *self.floats, *heading)
        point, pose = self.point, self.pose
        return (
            t_s,
            *(float(v) for v in point.position_m),
            *(float(v) for v in point.velocity_mps),
            *(float(v) for v in point.acceleration_mps2),
            float(pose.theta_rad),
            float(pose.v_mps),
            float(pose.omega_radps),
            *heading,
        )


class Chooser(Protocol):
    """Where a robot's reference comes from: an ancestor's, the leader's path or its own motion."""

    def choose(self, now_s: float, pose: MeasuredPose | None) -> Chosen | None:
        """The reference at `now_s` (given the robot's own measured pose), or None if there is none."""
        ...


class ReferenceSource:
    """The latest reference of each ancestor of one robot, and the choice among them."""

    def __init__(self, formation: Formation, number: int, stale_after_s: float) -> None:
        self.formation = formation
        self.number = number
        self.stale_after_s = stale_after_s
        self.ancestors = [robot.number for robot in formation.hierarchy.ancestors(number)]
        self.parent = self.ancestors[0] if self.ancestors else None
        self.latest: dict[int, ReferenceLike] = {}
        self.parent_pose: Pose | None = None
        self.departed: set[int] = set()
        # The robots between each ancestor and this one, top-down, ending with this robot.
        chain = [number, *self.ancestors]
        self._paths = {a: list(reversed(chain[: k + 2])) for k, a in enumerate(self.ancestors)}
        # Each robot on those paths: its level, whether it builds on a measured position, its offset h.
        self._steps: dict[int, tuple[int, bool, tuple[float, float]]] = {}
        for node in chain:
            spec = formation.level_of(node) if node != 0 else None
            if spec is not None:
                level = formation.hierarchy.robots[node].label.level
                hx, hy = (float(v) for v in formation.offsets_m[node])
                self._steps[node] = (level, spec.reference == "actual", (hx, hy))
        self._matrices: dict[int, tuple[tuple[np.ndarray, ...], tuple[Matrix, Matrix, Matrix]]] = {}

    def offer(self, ancestor: int, reference: ReferenceLike, now_s: float) -> bool:
        """Keep a reference; False (and ignored) if its timestamp lies in the future."""
        if reference.t - now_s > FUTURE_TOLERANCE_S:
            return False
        previous = self.latest.get(ancestor)
        if previous is None or reference.t >= previous.t:
            self.latest[ancestor] = reference
        return True

    def offer_parent_pose(self, pose: Pose, now_s: float) -> bool:
        if pose.t - now_s > FUTURE_TOLERANCE_S:
            return False
        self.parent_pose = pose
        return True

    def fresh(self, t_s: float, now_s: float) -> bool:
        return now_s - t_s <= self.stale_after_s

    def choose(self, now_s: float, actual_position_m: np.ndarray | None = None) -> Chosen | None:
        """The virtual leader at now from the nearest ancestor that is alive and fresh (or, while none
        is, from a departed one's last reference for HANDOVER_S, until the living one above it is heard).

        One robot's chain in plain floats (`place_one`, `pose_of_one`): the same virtual leader as
        `Formation.slot` applied level by level, without numpy's cost per call on one number."""
        for ancestor in self.ancestors:
            reference = self.latest.get(ancestor)
            if reference is not None and ancestor not in self.departed and self.fresh(reference.t, now_s):
                return self._chosen(ancestor, reference, now_s, actual_position_m)
        # Nobody living is fresh: a departed one's last, for a moment, if a living one above may stand in.
        handover_s = min(HANDOVER_S, self.stale_after_s)
        for k, ancestor in enumerate(self.ancestors):
            reference = self.latest.get(ancestor)
            if reference is None or ancestor not in self.departed or now_s - reference.t > handover_s:
                continue
            if any(above not in self.departed for above in self.ancestors[k + 1 :]):
                return self._chosen(ancestor, reference, now_s, actual_position_m)
        return None

    def at(self, ancestor: int, t_s: float, actual_position_m: np.ndarray | None = None) -> Chosen:
        """The virtual leader at `t_s` built on `ancestor`'s latest reference, as `choose` built it for now: the
        same reference carried further, and this robot's levels' F at `t_s` (for a vehicle's dead time)."""
        return self._chosen(ancestor, self.latest[ancestor], t_s, actual_position_m)

    def _chosen(
        self, ancestor: int, reference: ReferenceLike, now_s: float, actual_position_m: np.ndarray | None
    ) -> Chosen:
        """The virtual leader at now built on `ancestor`'s reference, level by level down to this robot."""
        r = reference
        dt = now_s - r.t
        half_dt_sq = 0.5 * dt * dt
        point: Point = (
            r.x + r.vx * dt + r.ax * half_dt_sq,
            r.y + r.vy * dt + r.ay * half_dt_sq,
            r.vx + r.ax * dt,
            r.vy + r.ay * dt,
            r.ax,
            r.ay,
        )
        heading = heading_of(r, dt)
        pose = (r.x, r.y, r.theta, r.v, r.omega)
        for node in self._paths[ancestor][1:]:
            # Only the robot's own step may use the parent's measured position.
            level, frame_actual, offset = self._steps[node]
            if frame_actual and actual_position_m is not None and node == self.number and ancestor == self.parent:
                point = (float(actual_position_m[0]), float(actual_position_m[1]), *point[2:])
            f, f_dot, f_ddot = self._transform(level, now_s, heading)
            point = place_one(point, f, f_dot, f_ddot, offset)
            pose = pose_of_one(point, pose[2])
        if len(self._paths[ancestor]) < 2:  # cannot happen: every path ends with this robot
            raise RuntimeError(f"no path from robot {ancestor} to robot {self.number}")
        floats = (*point, *pose[2:])
        return Chosen(None, None, heading, ancestor, dt, floats=floats)  # the arrays when read

    def _transform(self, level: int, now_s: float, heading: Heading) -> tuple[Matrix, Matrix, Matrix]:
        """The formation's F, Ḟ, F̈ of `level` as plain floats; converted again only when the formation
        hands out new ones (it hands out the same tuple while the level's F stays the same)."""
        arrays = self.formation.transform_at(level, now_s, heading)
        cached = self._matrices.get(level)
        if cached is not None and cached[0] is arrays:
            return cached[1]
        matrices = tuple(_matrix(a) for a in arrays)
        self._matrices[level] = (arrays, matrices)  # type: ignore[assignment]
        return matrices  # type: ignore[return-value]


def _matrix(array: np.ndarray) -> Matrix:
    (a, b), (c, d) = array.tolist()
    return (a, b), (c, d)
