"""The closest approach of slots along a formation transition and at its target.

A formation command that brings two slots closer than `[robot] min_separation_m` would drive two
robots into each other if the robots followed their slots; `fleet formation set` refuses one
unless forced (the agents' safety layers keep the robots apart whatever is commanded, but the
formation then cannot be reached). Slots are the virtual leaders on the leader's reference,
which a world-frame formation places the same wherever the leader is; a level that turns with the
leader ("leader" frame) is checked at `HEADINGS` leader headings, since its distances to other
levels' slots depend on the heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fleet.core.arrays import Array
from fleet.core.formation import Formation
from fleet.core.hierarchy import Label
from fleet.core.paths import LeaderState
from fleet.core.timeline import FormationCommand

SAMPLES = 101
"""Instants sampled along a transition (its target is always one of them)."""
HEADINGS = 16


@dataclass(frozen=True)
class Approach:
    """The closest two slots over the instants checked: their robots, how close and when."""

    distance_m: float
    first: Label | None
    second: Label | None
    at_s: float

    def describe(self) -> str:
        return f"the slots of {self.first} and {self.second} come {self.distance_m:.3f} m apart"


def pair_minima(formation: Formation, from_s: float, to_s: float, samples: int = SAMPLES) -> tuple[Array, Array]:
    """The closest each two slots come from `from_s` to `to_s` (fleet time) in `formation`, with every
    command it holds: distances (N, N) (inf on the diagonal) and when (N, N)."""
    times = np.unique(np.append(np.linspace(from_s, max(from_s, to_s), samples), to_s))
    turning = any(level.frame == "leader" for level in formation.levels)
    headings = np.linspace(0.0, 2.0 * math.pi, HEADINGS, endpoint=False) if turning else np.zeros(1)
    n = len(formation.hierarchy)
    closest = np.full((n, n), np.inf)
    at_s = np.full((n, n), from_s)
    for theta in headings:
        leader = LeaderState(0.0, 0.0, float(theta), 0.0, 0.0, 0.0, 0.0)
        positions = np.array([formation.virtual_leaders(leader, float(t))[0].position_m for t in times])
        gaps = np.linalg.norm(positions[:, :, None, :] - positions[:, None, :, :], axis=-1)
        gaps[:, np.arange(n), np.arange(n)] = np.inf
        k = np.argmin(gaps, axis=0)
        least = np.min(gaps, axis=0)
        closer = least < closest
        closest[closer], at_s[closer] = least[closer], times[k][closer]
    return closest, at_s


def closest_approach(formation: Formation, from_s: float, to_s: float, samples: int = SAMPLES) -> Approach:
    """The closest approach of any two slots from `from_s` to `to_s` (fleet time) in `formation`,
    with every command it holds (add the one to check first)."""
    closest, at_s = pair_minima(formation, from_s, to_s, samples)
    return _pick(formation, closest, at_s, np.ones_like(closest, dtype=bool))


def new_conflict(
    formation: Formation, level: int, command: FormationCommand, now_s: float, min_separation_m: float
) -> Approach | None:
    """The closest pair of slots that `command` on `level` brings under `min_separation_m` (closer than
    they would come without it) from now to its target, or None. A command that only undoes a conflict
    (every pair at least as far apart as without it) is no conflict. `formation` gets the command added."""
    end_s = command.start_s + command.duration_s
    before, _ = pair_minima(formation, now_s, end_s)
    formation.timeline(level).add(command)
    after, at_s = pair_minima(formation, now_s, end_s)
    worse = (after < min_separation_m) & (after < before - 1e-9)
    return _pick(formation, after, at_s, worse) if np.any(worse) else None


def _pick(formation: Formation, closest: Array, at_s: Array, mask: NDArray[np.bool_]) -> Approach:
    labels = [robot.label for robot in formation.hierarchy.robots]
    if len(labels) < 2 or not np.any(mask):
        return Approach(math.inf, None, None, float(at_s.flat[0]) if at_s.size else 0.0)
    i, j = np.unravel_index(np.argmin(np.where(mask, closest, np.inf)), closest.shape)
    return Approach(float(closest[i, j]), labels[min(i, j)], labels[max(i, j)], float(at_s[i, j]))
