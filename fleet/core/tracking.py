"""Tracking a virtual leader: the error (eq. 4), the law C (eqs. 12–13), V (eq. 9) and Theorem 2.

With the paper's typos mended (NOTES.md): K_u is K_y and K_e is K_θ, so
v = K_x x_e + v̄ cos θ_e,  ω = ω̄ + K_y v̄ y_e + K_θ K_y sin θ_e,
V = ½x_e² + ½y_e² + (1 − cos θ_e)/K_y,  V̇ = −K_x x_e² − K_θ sin² θ_e.
The linearisation A's characteristic polynomial is s³ + a₁s² + a₂s + a₃ with
a₁ = K_x + K_θK_y, a₂ = ω̄² + K_y v̄² + K_xK_yK_θ, a₃ = K_xK_y v̄² + K_θK_y ω̄².
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleet.core.angles import wrap_angle, wrap_pi
from fleet.core.arrays import Array
from fleet.core.virtual_leader import UnicyclePose


@dataclass(frozen=True)
class Gains:
    kx: float = 1.0
    ky: float = 1.0
    ktheta: float = 1.0

    def __post_init__(self) -> None:
        for name in ("kx", "ky", "ktheta"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"gain {name} must be finite and > 0 (got {value})")


@dataclass(frozen=True)
class TrackingError:
    """(x_e, y_e, θ_e): the reference seen from the robot's body frame, θ_e wrapped."""

    x_m: Array
    y_m: Array
    theta_rad: Array


def tracking_error(
    x_m: Array | float, y_m: Array | float, theta_rad: Array | float, reference: UnicyclePose
) -> TrackingError:
    """Eq. (4)."""
    dx = reference.x_m - np.asarray(x_m, dtype=np.float64)
    dy = reference.y_m - np.asarray(y_m, dtype=np.float64)
    c, s = np.cos(theta_rad), np.sin(theta_rad)
    return TrackingError(c * dx + s * dy, -s * dx + c * dy, wrap_angle(reference.theta_rad - np.asarray(theta_rad)))


def control(error: TrackingError, reference: UnicyclePose, gains: Gains) -> tuple[Array, Array]:
    """The law C: (v, ω) from the tracking error and the reference's v̄, ω̄ (eqs. 12–13)."""
    v = gains.kx * error.x_m + reference.v_mps * np.cos(error.theta_rad)
    omega = (
        reference.omega_radps
        + gains.ky * reference.v_mps * error.y_m
        + gains.ktheta * gains.ky * np.sin(error.theta_rad)
    )
    return v, omega


def lyapunov(error: TrackingError, gains: Gains) -> Array:
    """V of eq. (9)."""
    return 0.5 * error.x_m**2 + 0.5 * error.y_m**2 + (1.0 - np.cos(error.theta_rad)) / gains.ky


def lyapunov_rate(error: TrackingError, gains: Gains) -> Array:
    """V̇ along the closed loop under C (eq. 11): −K_x x_e² − K_θ sin² θ_e."""
    return -gains.kx * error.x_m**2 - gains.ktheta * np.sin(error.theta_rad) ** 2


def error_dynamics(
    error: TrackingError, v_mps: Array, omega_radps: Array, reference: UnicyclePose
) -> tuple[Array, Array, Array]:
    """Eq. (5): the time derivative of (x_e, y_e, θ_e) for given robot inputs."""
    dx = omega_radps * error.y_m - v_mps + reference.v_mps * np.cos(error.theta_rad)
    dy = -omega_radps * error.x_m + reference.v_mps * np.sin(error.theta_rad)
    dtheta = reference.omega_radps - omega_radps
    return dx, dy, dtheta


def linearisation(v_ref_mps: float, omega_ref_radps: float, gains: Gains) -> Array:
    """Theorem 2's A at a reference moving with (v̄, ω̄)."""
    return np.array(
        [
            [-gains.kx, omega_ref_radps, 0.0],
            [-omega_ref_radps, 0.0, v_ref_mps],
            [0.0, -gains.ky * v_ref_mps, -gains.ktheta * gains.ky],
        ]
    )


def characteristic_coefficients(v_ref_mps: float, omega_ref_radps: float, gains: Gains) -> tuple[float, float, float]:
    """(a₁, a₂, a₃) of det(sI − A) = s³ + a₁s² + a₂s + a₃."""
    kx, ky, kt = gains.kx, gains.ky, gains.ktheta
    v2, w2 = v_ref_mps**2, omega_ref_radps**2
    return kx + kt * ky, w2 + ky * v2 + kx * ky * kt, kx * ky * v2 + kt * ky * w2


def routh_hurwitz_stable(a1: float, a2: float, a3: float) -> bool:
    """Whether s³ + a₁s² + a₂s + a₃ has every root in the open left half-plane."""
    return a1 > 0.0 and a2 > 0.0 and a3 > 0.0 and a1 * a2 > a3


def exponentially_stable(v_ref_mps: float, omega_ref_radps: float, gains: Gains) -> bool:
    """Theorem 2's verdict; false exactly when the reference is at rest (v̄ = ω̄ = 0)."""
    return routh_hurwitz_stable(*characteristic_coefficients(v_ref_mps, omega_ref_radps, gains))


def tracking_error_one(
    x_m: float, y_m: float, theta_rad: float, ref_x_m: float, ref_y_m: float, ref_theta_rad: float
) -> tuple[float, float, float]:
    """Eq. (4) for one robot in plain floats: (x_e, y_e, θ_e), as `tracking_error` computes it."""
    dx, dy = ref_x_m - x_m, ref_y_m - y_m
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return c * dx + s * dy, -s * dx + c * dy, wrap_pi(ref_theta_rad - theta_rad)


def control_one(
    x_e_m: float, y_e_m: float, theta_e_rad: float, ref_v_mps: float, ref_omega_radps: float, gains: Gains
) -> tuple[float, float]:
    """The law C for one robot in plain floats, as `control` computes it."""
    v = gains.kx * x_e_m + ref_v_mps * math.cos(theta_e_rad)
    omega = ref_omega_radps + gains.ky * ref_v_mps * y_e_m + gains.ktheta * gains.ky * math.sin(theta_e_rad)
    return v, omega
