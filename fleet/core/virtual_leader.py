"""The virtual-leader map T (paper eq. 3), with analytic derivatives, composed level by level.

A reference centre is carried as its position, velocity and acceleration (NOTES.md): a slot
ξ = ξ_C + F h then has ξ̇ = ξ̇_C + Ḟ h and ξ̈ = ξ̈_C + F̈ h, and the result is again a reference
centre, so T(F2, T(F1, leader)) is two applications of `place`. The unicycle pose of a centre
is θ = atan2(ẏ, ẋ), v = |ξ̇|, ω = (ẋÿ − ẏẍ)/v². Where the centre is at rest (v below
`MIN_HEADING_SPEED_MPS`) its heading is undefined: the caller's fallback heading is used and ω = 0.

Every function broadcasts over leading axes, so one call serves one robot or a whole fleet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleet.core.arrays import Array

MIN_HEADING_SPEED_MPS = 1e-6
"""Below this speed a centre has no heading of its own (not the same as at rest: see
`steering.REST_SPEED_MPS`, where the tracking law gives way to the rest policy)."""


@dataclass(frozen=True)
class Kinematics:
    """Position, velocity and acceleration of a point in the world frame, shape (..., 2) each."""

    position_m: Array
    velocity_mps: Array
    acceleration_mps2: Array

    def extrapolated(self, dt_s: float | Array) -> Kinematics:
        """The same point dt later, at constant acceleration."""
        dt = np.asarray(dt_s, dtype=np.float64)[..., None]
        return Kinematics(
            self.position_m + self.velocity_mps * dt + 0.5 * self.acceleration_mps2 * dt * dt,
            self.velocity_mps + self.acceleration_mps2 * dt,
            self.acceleration_mps2,
        )


@dataclass(frozen=True)
class UnicyclePose:
    """A unicycle reference: pose and the velocities that keep it on its path, shape (...,) each."""

    x_m: Array
    y_m: Array
    theta_rad: Array
    v_mps: Array
    omega_radps: Array


def unicycle_kinematics(
    x_m: Array | float,
    y_m: Array | float,
    theta_rad: Array | float,
    v_mps: Array | float,
    omega_radps: Array | float,
    dv_mps2: Array | float = 0.0,
) -> Kinematics:
    """The point kinematics of a unicycle: ξ̈ = v̇(cos θ, sin θ) + vω(−sin θ, cos θ)."""
    theta = np.asarray(theta_rad, dtype=np.float64)
    v = np.asarray(v_mps, dtype=np.float64)
    omega = np.asarray(omega_radps, dtype=np.float64)
    dv = np.asarray(dv_mps2, dtype=np.float64)
    heading = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    normal = np.stack([-np.sin(theta), np.cos(theta)], axis=-1)
    position = np.stack(np.broadcast_arrays(np.asarray(x_m, float), np.asarray(y_m, float)), axis=-1)
    return Kinematics(
        position,
        v[..., None] * heading,
        dv[..., None] * heading + (v * omega)[..., None] * normal,
    )


def _apply(f: Array, h: Array) -> Array:
    return np.einsum("...ij,...j->...i", f, h)


def place(centre: Kinematics, f: Array, f_dot: Array, f_ddot: Array, offset_m: Array) -> Kinematics:
    """T's position part: the slot at offset h from `centre` under F(t), with its derivatives."""
    h = np.asarray(offset_m, dtype=np.float64)
    return Kinematics(
        centre.position_m + _apply(f, h),
        centre.velocity_mps + _apply(f_dot, h),
        centre.acceleration_mps2 + _apply(f_ddot, h),
    )


def pose_of(point: Kinematics, fallback_theta_rad: Array | float) -> UnicyclePose:
    """T's unicycle part: heading, speed and turn rate of a moving point (eq. 3, with atan2)."""
    vx, vy = point.velocity_mps[..., 0], point.velocity_mps[..., 1]
    ax, ay = point.acceleration_mps2[..., 0], point.acceleration_mps2[..., 1]
    speed_sq = vx * vx + vy * vy
    speed = np.sqrt(speed_sq)
    moving = speed > MIN_HEADING_SPEED_MPS
    safe_sq = np.where(moving, speed_sq, 1.0)
    theta = np.where(moving, np.arctan2(vy, vx), np.asarray(fallback_theta_rad, dtype=np.float64))
    omega = np.where(moving, (vx * ay - vy * ax) / safe_sq, 0.0)
    return UnicyclePose(point.position_m[..., 0], point.position_m[..., 1], theta, np.where(moving, speed, 0.0), omega)


def leader_frame(
    f: Array,
    f_dot: Array,
    f_ddot: Array,
    theta_rad: float,
    omega_radps: float,
    domega_radps2: float,
) -> tuple[Array, Array, Array]:
    """F expressed in a frame that turns with a heading θ(t): G = Q(θ)·F and its derivatives.

    Q is the standard (counter-clockwise) rotation, Q' = Q·J with J = [[0, −1], [1, 0]], so
    Ġ = ω Q J F + Q Ḟ and G̈ = (ω̇ Q J − ω² Q) F + 2ω Q J Ḟ + Q F̈.
    """
    c, s = np.cos(theta_rad), np.sin(theta_rad)
    q = np.array([[c, -s], [s, c]])
    qj = np.array([[-s, -c], [c, -s]])
    g = q @ f
    g_dot = omega_radps * qj @ f + q @ f_dot
    g_ddot = (domega_radps2 * qj - omega_radps**2 * q) @ f + 2.0 * omega_radps * qj @ f_dot + q @ f_ddot
    return g, g_dot, g_ddot


Point = tuple[float, float, float, float, float, float]
"""One point's kinematics in plain floats: (x, y, ẋ, ẏ, ẍ, ÿ)."""
Matrix = tuple[tuple[float, float], tuple[float, float]]
"""A 2 × 2 matrix in plain floats, row by row."""


def place_one(centre: Point, f: Matrix, f_dot: Matrix, f_ddot: Matrix, offset_m: tuple[float, float]) -> Point:
    """`place` for one point in plain floats (numpy costs about a microsecond a call on one number)."""
    hx, hy = offset_m
    return (
        centre[0] + (f[0][0] * hx + f[0][1] * hy),
        centre[1] + (f[1][0] * hx + f[1][1] * hy),
        centre[2] + (f_dot[0][0] * hx + f_dot[0][1] * hy),
        centre[3] + (f_dot[1][0] * hx + f_dot[1][1] * hy),
        centre[4] + (f_ddot[0][0] * hx + f_ddot[0][1] * hy),
        centre[5] + (f_ddot[1][0] * hx + f_ddot[1][1] * hy),
    )


def pose_of_one(point: Point, fallback_theta_rad: float) -> tuple[float, float, float, float, float]:
    """`pose_of` for one point in plain floats: (x, y, θ, v, ω)."""
    x, y, vx, vy, ax, ay = point
    speed_sq = vx * vx + vy * vy
    speed = math.sqrt(speed_sq)
    if speed > MIN_HEADING_SPEED_MPS:
        return x, y, math.atan2(vy, vx), speed, (vx * ay - vy * ax) / speed_sq
    return x, y, fallback_theta_rad, 0.0, 0.0


def kinematics_of_point(point: Point) -> Kinematics:
    """A point in plain floats as the core's Kinematics (arrays of shape (2,))."""
    return Kinematics(np.array(point[0:2]), np.array(point[2:4]), np.array(point[4:6]))


def unicycle_pose_of(pose: tuple[float, float, float, float, float]) -> UnicyclePose:
    """A pose in plain floats (x, y, θ, v, ω) as the core's UnicyclePose (arrays of shape ())."""
    x, y, theta, v, omega = pose
    return UnicyclePose(np.array(x), np.array(y), np.array(theta), np.array(v), np.array(omega))
