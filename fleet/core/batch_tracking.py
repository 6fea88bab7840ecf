"""Batched pieces of a host's control step: many robots' slots and poses carried to now, as arrays.

The per-robot path does the same one robot at a time (`Formation.slot` and `pose_of` on a
reference robot's virtual leader; `extrapolated_pose` on a measured pose); these take every
robot of a group at once with the same arithmetic, element by element, so the results agree.
"""

from __future__ import annotations

import numpy as np

from fleet.core.arrays import Array
from fleet.core.unicycle import arc
from fleet.core.virtual_leader import Kinematics, UnicyclePose, pose_of

MAX_POSE_EXTRAPOLATION_S = 0.5
"""As the per-robot path: a measured pose is carried along its arc at most this far."""
MIN_EXTRAPOLATION_S = 1e-4
"""Below this a measured pose is used as it is (under 0.1 mm at the speeds of a ground robot)."""


def slots(
    centres: Array, thetas_rad: Array, offsets_m: Array, f: Array, f_dot: Array, f_ddot: Array
) -> tuple[Kinematics, UnicyclePose]:
    """The slots at `offsets_m` (N, 2) from `centres` (N, 6: x, y, ẋ, ẏ, ẍ, ÿ) under one F, Ḟ, F̈,
    and their unicycle poses (a slot at rest keeps its centre's heading, `thetas_rad`)."""
    point = Kinematics(
        centres[:, 0:2] + np.einsum("ij,nj->ni", f, offsets_m),
        centres[:, 2:4] + np.einsum("ij,nj->ni", f_dot, offsets_m),
        centres[:, 4:6] + np.einsum("ij,nj->ni", f_ddot, offsets_m),
    )
    return point, pose_of(point, thetas_rad)


def extrapolated_poses(poses: Array, now_s: float) -> tuple[Array, Array, Array]:
    """Measured poses (N, 6: t, x, y, θ, v, ω) carried to now along their own arcs: x, y, θ."""
    t, x, y, theta, v, omega = poses.T
    dt = np.minimum(np.maximum(now_s - t, 0.0), MAX_POSE_EXTRAPOLATION_S)
    moved = dt >= MIN_EXTRAPOLATION_S
    if not moved.any():
        return x.copy(), y.copy(), theta.copy()
    xs, ys, thetas = arc(x, y, theta, v, omega, dt)  # type: ignore[arg-type]
    return np.where(moved, xs, x), np.where(moved, ys, y), np.where(moved, thetas, theta)
