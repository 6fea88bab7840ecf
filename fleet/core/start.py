"""Where a fleet's robots start: every slot before the fleet moves, each follower's moved by an error.

Pure maths over the formation, so that an agent (its simulated vehicle's start) and the one-process
simulator place robots alike without an agent loading the simulator."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fleet.core.arrays import Array
from fleet.core.formation import Formation
from fleet.core.paths import LeaderState


def start_poses(formation: Formation, leader: LeaderState, start_error: Sequence[float]) -> Array:
    """Where the simulated robots start, shape (N, 3): every slot before the fleet moves (one pass
    of T over the fleet), each follower's moved by `start_error` (dx, dy, dθ).

    `formation` must hold no commands yet.
    """
    _, poses = formation.virtual_leaders(leader, t_s=0.0)
    starts = np.stack([poses.x_m, poses.y_m, poses.theta_rad], axis=-1).astype(np.float64)
    starts[1:] += np.asarray(start_error, dtype=np.float64)
    return starts
