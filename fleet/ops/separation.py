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

from fleet.core.formation import Formation
from fleet.core.hierarchy import Label
from fleet.core.paths import LeaderState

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


def closest_approach(formation: Formation, from_s: float, to_s: float, samples: int = SAMPLES) -> Approach:
    """The closest approach of any two slots from `from_s` to `to_s` (fleet time) in `formation`,
    with every command it holds (add the one to check first)."""
    times = np.unique(np.append(np.linspace(from_s, max(from_s, to_s), samples), to_s))
    turning = any(level.frame == "leader" for level in formation.levels)
    headings = np.linspace(0.0, 2.0 * math.pi, HEADINGS, endpoint=False) if turning else np.zeros(1)
    labels = [robot.label for robot in formation.hierarchy.robots]
    n = len(labels)
    if n < 2:
        return Approach(math.inf, None, None, from_s)
    best = Approach(math.inf, None, None, from_s)
    for theta in headings:
        leader = LeaderState(0.0, 0.0, float(theta), 0.0, 0.0, 0.0, 0.0)
        positions = np.array([formation.virtual_leaders(leader, float(t))[0].position_m for t in times])
        gaps = np.linalg.norm(positions[:, :, None, :] - positions[:, None, :, :], axis=-1)
        gaps[:, np.arange(n), np.arange(n)] = np.inf
        k, i, j = np.unravel_index(np.argmin(gaps), gaps.shape)
        if gaps[k, i, j] < best.distance_m:
            best = Approach(float(gaps[k, i, j]), labels[i], labels[j], float(times[k]))
    return best
